"""File helpers: atomic result folders, JSON encoding, provenance."""

from .atomic import atomic_output_dir, write_json
from .provenance import file_sha256, provenance

__all__ = ["atomic_output_dir", "write_json", "file_sha256", "provenance"]
