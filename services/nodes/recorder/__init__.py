"""The Rerun recorder node: ingest (service), scene and blueprint, picture."""

import os

# The recorder says each failed write of its file in a line of its own (service.py,
# docs/faults.md); the SDK's file writer logs the same failure twice more, as an error and
# a warning. Those are left out unless the user sets RUST_LOG. Before rerun is imported:
# its logger reads RUST_LOG once, then.
os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd=off")
