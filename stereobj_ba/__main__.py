"""`python -m stereobj_ba` and the `stereobj-ba` script: the command line (stereobj_ba/cli.py).

The command line's own imports (click, numpy) happen here, inside the Ctrl-C handling: a Ctrl-C in
the first quarter second is "aborted" and exit 130 as later, not a KeyboardInterrupt traceback.
"""
import sys


def run():
    try:
        from .cli import main
    except KeyboardInterrupt:
        print("\naborted", file=sys.stderr)
        sys.exit(130)
    main(prog_name="stereobj-ba")


if __name__ == "__main__":
    run()
