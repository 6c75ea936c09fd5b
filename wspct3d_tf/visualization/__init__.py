"""Headless pictures: BEV, image overlays, PR curves (written to files)."""
