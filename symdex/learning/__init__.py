"""Learning components of SYMDEX: equivariant actor-critic networks and their training glue."""
