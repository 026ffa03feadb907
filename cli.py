"""The ``imaginenav`` command line, for ``python cli.py ...`` from a checkout. The app is installed as
:mod:`imaginenav_eval.cli.app` (the ``imaginenav`` command); this file only re-exports it."""

from imaginenav_eval.cli.app import app, main

__all__ = ["app", "main"]

if __name__ == "__main__":
    main()
