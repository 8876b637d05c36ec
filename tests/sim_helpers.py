"""Small scenarios built in code for the simulation tests (tests/test_sim_*.py)."""


def scenario_doc(bodies, sensors, duration=4.0, extra=None):
    """A parsed-TOML scenario: the source body ``src`` level at 1 m, plus ``bodies`` and ``sensors``."""
    doc = {
        "scenario": {"name": "test", "duration": duration},
        "units": {"length": "m", "angle": "deg", "time": "s", "euler": "ZYX"},
        "pulses": {"start_s": 1.0},
        "source": {"body": "src"},
        "body": [{"name": "src", "parent": "world", "position": [0.0, 0.0, 1.0]}] + bodies,
        "sensor": sensors,
    }
    doc.update(extra or {})
    return doc
