//! 2-d convolution kernels (NCHW, weight [out, in, kh, kw], cross-correlation, zero padding): forward, input gradient, weight gradient.
