"""Front-view XYZ map, ground planes and the proposal modules (UPM, UVPM)."""
