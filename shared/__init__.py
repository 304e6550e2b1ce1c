"""What every wheelmesh service shares: wire messages, key expressions, the Zenoh session
helper, the typed publish/subscribe layer, parameters, and the pure kinematics."""
