"""The Rerun room: the viewer process, the recording writer and the reader of recordings."""
