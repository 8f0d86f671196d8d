"""File helpers: atomic result folders, JSON encoding, TOML reading/writing, provenance."""

from .atomic import atomic_output_dir, write_json
from .provenance import file_sha256, provenance
from .toml import TOMLDecodeError, dumps_toml, loads_toml, read_toml, write_toml

__all__ = ["atomic_output_dir", "write_json", "file_sha256", "provenance",
           "TOMLDecodeError", "read_toml", "loads_toml", "dumps_toml", "write_toml"]
