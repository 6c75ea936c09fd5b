"""`FastConv2D`: `keras.layers.Conv2D` with the same maths and weights, cheaper gradients.

Why (measured, issue 15): on TensorFlow's CPU kernels, `Conv2DBackpropInput` at the
small spatial sizes of the student's ResNet (2 x 2 and 1 x 1 in stages 4-5 at 32 x 32
crops, 128 crops a batch) took 10-70x the forward convolution and ~60 % of a
train step. Two exact rewrites avoid it:

* 1 x 1 kernels (any stride): `x[:, ::s, ::s] @ W[0, 0]`, a strided slice and a matmul;
  both gradients are matmuls.
* odd k x k kernels, stride 1, "same" padding on a 1 x 1 map (ResNet stage 5 at 32 x 32
  crops): every tap but the centre sees zero padding, so it is `x @ W[k // 2, k // 2]`.
* odd k x k kernels, stride 1, "same" padding, dilation 1: the forward is TF's
  convolution; the input gradient is computed as a *forward* convolution of the
  output gradient with the kernel flipped spatially and its channels transposed
  (exact for symmetric "same" padding), the kernel gradient as a forward VALID
  convolution of the padded input with the output gradient, batch and channels
  swapped (1.1-2.9x faster than `Conv2DBackpropFilter` at every shape of the demo's
  student, measured one by one).

Every other configuration (strided k > 1, dilation, groups, channels_first) is plain
`Conv2D`. Weights have Conv2D's layout and names, so checkpoints load either way.
"""

from __future__ import annotations

import keras
import tensorflow as tf
from keras import ops


@tf.custom_gradient
def conv2d_same_forward_grad(x, w):
    """conv2d(x, w, stride 1, SAME) whose input gradient is a forward convolution.

    x: [N, H, W, Cin]; w: [k, k, Cin, Cout] with odd k -> [N, H, W, Cout].
    """
    y = tf.nn.conv2d(x, w, 1, "SAME")

    def grad(dy):
        w_flip = tf.transpose(tf.reverse(w, [0, 1]), [0, 1, 3, 2])  # [k, k, Cout, Cin]
        dx = tf.nn.conv2d(dy, w_flip, 1, "SAME")
        # dw[i, j, ci, co] = sum_{n, y, x} x_pad[n, y + i, x + j, ci] * dy[n, y, x, co]: a VALID
        # forward convolution with batch and channels swapped (Cin as batch, N as channels).
        kh, kw = w.shape[0], w.shape[1]
        x_pad = tf.pad(x, [[0, 0], [kh // 2, kh // 2], [kw // 2, kw // 2], [0, 0]])
        dw = tf.nn.conv2d(tf.transpose(x_pad, [3, 1, 2, 0]), tf.transpose(dy, [1, 2, 0, 3]), 1, "VALID")
        return dx, tf.transpose(dw, [1, 2, 0, 3])  # [Cin, k, k, Cout] -> [k, k, Cin, Cout]

    return y, grad


@keras.saving.register_keras_serializable(package="wspct3d")
class FastConv2D(keras.layers.Conv2D):
    """Conv2D (same arguments, same weights) with the cheaper gradients of the module docstring."""

    def _fast_path(self, kernel_shape) -> str | None:
        if (self.data_format != "channels_last" or tuple(self.dilation_rate) != (1, 1) or self.groups != 1):
            return None
        kh, kw = int(kernel_shape[0]), int(kernel_shape[1])
        if (kh, kw) == (1, 1):
            return "matmul"
        if tuple(self.strides) == (1, 1) and self.padding == "same" and kh % 2 and kw % 2:
            return "same"
        return None

    def convolution_op(self, inputs, kernel):
        path = self._fast_path(kernel.shape)
        if path == "matmul":
            sy, sx = self.strides
            x = inputs[:, ::sy, ::sx, :] if (sy, sx) != (1, 1) else inputs  # [N, H', W', Cin]
            return ops.matmul(x, ops.convert_to_tensor(kernel)[0, 0])  # [N, H', W', Cout]
        if path == "same":
            if tuple(inputs.shape[1:3]) == (1, 1):  # 1 x 1 map: zero padding leaves the centre tap only
                kh, kw = int(kernel.shape[0]), int(kernel.shape[1])
                return ops.matmul(inputs, ops.convert_to_tensor(kernel)[kh // 2, kw // 2])
            return conv2d_same_forward_grad(inputs, tf.identity(kernel))  # a tensor, not the variable
        return super().convolution_op(inputs, kernel)
