"""The slave site: the shared site machinery plus the environment (the scene it touches)."""
