"""The ``imaginenav`` command line: the app is :mod:`imaginenav_eval.cli.app`; the command modules
beside it (``sim``, ``agent``, ``memory``, ``pointnav``, ``evaluation``) and the shared pieces
(``options``). Kept empty so that a command module importing ``options`` does not load the app."""
