"""The site room: one site's tick (``engine``), its process loop, pacing and safe hold."""
