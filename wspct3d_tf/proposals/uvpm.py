"""Registers UVPM as proposal module "uvpm" (`tools/proposals.py --module uvpm`).

`proposals.recall` imports this module when present; the proposer lives in
`proposals.uvpm_module`. The trained network comes from `uvpm.model_path`
(e.g. `--set uvpm.model_path=RUN/uvpm.keras`).
"""

from __future__ import annotations

from wspct3d_tf.proposals.recall import register_proposal_module
from wspct3d_tf.proposals.uvpm_module import uvpm_proposals

register_proposal_module("uvpm", uvpm_proposals)
