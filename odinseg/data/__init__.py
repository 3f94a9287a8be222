"""Scenes, label spaces, and readers/writers for posed RGB-D data."""
