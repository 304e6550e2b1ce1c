"""Tools: commands that start, drive and measure the mesh. They reach nodes only by
starting them as processes, and otherwise import only `shared`."""
