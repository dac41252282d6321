"""GUI panels of the viser app; each builds one folder and keeps its handles for updates."""
