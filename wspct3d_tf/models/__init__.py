"""Keras models: teacher, student, UVPM, and their layers."""
