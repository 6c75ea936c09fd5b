"""Synthetic KITTI-format scenes: a simulated HDL-64E, a rendered camera image, labels.

    from wspct3d_tf.data.synthetic import generate_dataset
    generate_dataset("data/synthetic", frames=40, seed=0)
"""

from wspct3d_tf.data.synthetic.generate import (SyntheticFrame, benchmark_generator, frame_rng, generate_dataset,
                                                generate_frame, split_ids)

__all__ = ["SyntheticFrame", "benchmark_generator", "frame_rng", "generate_dataset", "generate_frame", "split_ids"]
