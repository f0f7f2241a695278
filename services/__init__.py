"""FreeCap services: the processes of the live system, the wire schema, the bus keys, the CLI."""
