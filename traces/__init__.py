"""Bandwidth traces: readers (Ghent 4G logs, Mahimahi, CSV), the `Trace` type, catalogue."""

from traces.catalogue import CATALOGUE, catalogue_path, load_trace
from traces.readers import mahimahi_text, read_csv, read_ghent, read_mahimahi, read_trace_file
from traces.trace import Trace

__all__ = [
    "CATALOGUE",
    "Trace",
    "catalogue_path",
    "load_trace",
    "mahimahi_text",
    "read_csv",
    "read_ghent",
    "read_mahimahi",
    "read_trace_file",
]
