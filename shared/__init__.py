"""What every wheelmesh process shares, in three layers (each imports only those before it):

- `shared.core`: pure math, no I/O, no Zenoh (kinematics, goal execution, calibration,
  the lockstep barrier, mission figures);
- `shared.contract`: the wire contract (messages, key expressions, parameters, the course);
- `shared.mesh`: the Zenoh side (session flags, typed bus, service loop, lockstep
  participant, wheel driver, process supervision).
"""
