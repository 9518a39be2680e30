"""Readers: one module per trajectory file format, each returning `Tracks`."""

from immp_core.data.readers.ethucy import read_ethucy
from immp_core.data.readers.sit import read_sit
from immp_core.data.readers.table import read_table
from immp_core.data.readers.thor import read_thor

__all__ = ["read_ethucy", "read_sit", "read_table", "read_thor"]
