"""The master site: the shared site machinery plus the operator (the hand on the master)."""
