//! Pooling and resizing as graph ops over the raw loops of `kernels::pool`.

use crate::kernels::pool::{
    max_pool2d_backward, max_pool2d_forward, nearest_taps, pooled_size, resize_trilinear_forward,
    upsample_nearest2d_backward, upsample_nearest2d_forward,
};
use crate::tensor::{Float, Tensor};

impl<T: Float> Tensor<T> {
    /// `max_pool2d(x, k, stride, padding)` on (N, C, H, W), floor mode, padding never wins, a NaN in the window
    /// gives NaN. The gradient goes to the first maximum (or NaN) in window scan order.
    pub fn max_pool2d(&self, k: usize, stride: usize, pad: usize) -> Tensor<T> {
        assert_eq!(self.rank(), 4, "max_pool2d input must be (N, C, H, W)");
        let (n, c, h, w) = (self.dim(0), self.dim(1), self.dim(2), self.dim(3));
        assert!(
            pad * 2 <= k,
            "max_pool2d: padding must be at most half the kernel"
        );
        let (ho, wo) = (
            pooled_size(h, k, stride, pad),
            pooled_size(w, k, stride, pad),
        );
        let keep = crate::autograd::is_grad_enabled() && self.requires_grad();
        let (out, arg) = max_pool2d_forward(self.data(), n * c, (h, w), (k, stride, pad), keep);
        let in_shape = self.shape().to_vec();
        Tensor::from_op(
            out,
            vec![n, c, ho, wo],
            "max_pool2d",
            vec![self.clone()],
            move |g, _| {
                let gx = max_pool2d_backward(g.data(), &arg, n * c, h * w);
                vec![Some(Tensor::from_vec(gx, &in_shape))]
            },
        )
    }

    /// Nearest-neighbour resize of (N, C, H, W) to (N, C, oh, ow) with PyTorch's `mode="nearest"` rule
    /// src = floor(dst · in / out). The gradient sums over the copies.
    pub fn upsample_nearest2d(&self, oh: usize, ow: usize) -> Tensor<T> {
        assert_eq!(
            self.rank(),
            4,
            "upsample_nearest2d input must be (N, C, H, W)"
        );
        let (n, c, h, w) = (self.dim(0), self.dim(1), self.dim(2), self.dim(3));
        let (sy, sx) = nearest_taps(h, w, oh, ow);
        let out = upsample_nearest2d_forward(self.data(), n * c, (h, w), (&sy, &sx));
        let in_shape = self.shape().to_vec();
        Tensor::from_op(
            out,
            vec![n, c, oh, ow],
            "upsample_nearest2d",
            vec![self.clone()],
            move |g, _| {
                let gx = upsample_nearest2d_backward(g.data(), n * c, (h, w), (&sy, &sx));
                vec![Some(Tensor::from_vec(gx, &in_shape))]
            },
        )
    }

    /// Trilinear resize of (N, C, D, H, W) to `size` with `align_corners=False` (PyTorch `nn.Upsample`):
    /// src = max(0, (dst + 0.5) · in/out - 0.5). Forward only (no gradient).
    pub fn resize_trilinear(&self, size: [usize; 3]) -> Tensor<T> {
        assert_eq!(
            self.rank(),
            5,
            "resize_trilinear input must be (N, C, D, H, W)"
        );
        let (n, c) = (self.dim(0), self.dim(1));
        let ins = [self.dim(2), self.dim(3), self.dim(4)];
        let out = resize_trilinear_forward(self.data(), n * c, ins, size);
        Tensor::from_vec(out, &[n, c, size[0], size[1], size[2]])
    }
}
