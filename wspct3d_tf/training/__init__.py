"""Distillation training: data pipeline, losses, the teacher-student model, callbacks."""
