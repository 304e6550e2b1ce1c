"""The wheelmesh processes: each module or sub-package is one service or client."""
