"""The Zenoh side of every process: session, typed bus, service loop, lockstep,
supervision of service processes."""
