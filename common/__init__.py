"""Shared by the dvla server and client: wire codec, tensor layout, experiment schema."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("decent-vla")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0+source"
