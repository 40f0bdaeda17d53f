"""``lightfit --version``: the versions of lightfit and what it runs on (also recorded in result.json)."""

from __future__ import annotations

import argparse
import sys

from lightfit.cli.console import PROG


class VersionAction(argparse.Action):
    """``--version``, computed only when asked (it imports jax)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text())
        parser.exit()


def versions() -> dict[str, str]:
    import importlib.metadata

    import lightfit

    out = {"lightfit": lightfit.__version__}
    for package in ("jax", "jaxlib", "optimistix", "equinox"):
        try:
            out[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            out[package] = "unknown"
    out["python"] = ".".join(map(str, sys.version_info[:3]))
    return out


def version_text() -> str:
    v = versions()
    return (f"{PROG} {v['lightfit']} (jax {v['jax']}, optimistix {v['optimistix']}, equinox {v['equinox']}, "
            f"python {v['python']})")
