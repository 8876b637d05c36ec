"""Wire formats only: bytes in, typed messages out, and back. No I/O, no asyncio, no numpy.

Modules: ``xbus`` (the Xsens Xbus Master / MTx protocol) and ``coil`` (our coil driver board).
"""
