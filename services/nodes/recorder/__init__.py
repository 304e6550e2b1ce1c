"""The Rerun recorder node: ingest (service), scene and blueprint, picture."""
