"""``python -m lightfit``: the same as the ``lightfit`` command (see `lightfit.cli`)."""

from lightfit.cli import entrypoint

if __name__ == "__main__":
    entrypoint()
