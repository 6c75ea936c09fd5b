"""Box geometry, IoU and NMS (vectorised numpy; TF where a graph needs it)."""
