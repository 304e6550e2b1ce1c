"""wheelmesh's programs: mesh nodes (`services.nodes`) and tools (`services.tools`),
dispatched by `services.cli`."""
