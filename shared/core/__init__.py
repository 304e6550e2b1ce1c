"""Pure math: no I/O, no Zenoh, no import of the project outside `shared.core`."""
