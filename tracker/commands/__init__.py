"""One module per ``tracker`` sub-command.

Each module defines ``NAME`` (the sub-command, e.g. ``"decode"``), ``HELP`` (one line),
``add_arguments(parser)`` and ``main(args) -> int``. ``tracker.cli`` discovers them, so adding a
command never touches a shared file.
"""
