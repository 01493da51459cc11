"""The network room: the wire format, the Zenoh link, clock offsets, the channel configuration
and the roles (which site sends which direction)."""
