"""The PyBullet simulator service: physics, world, robot model and the sim clock."""
