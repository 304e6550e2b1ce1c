"""Mesh nodes, one module or package each. A node imports only `shared`, never another node."""
