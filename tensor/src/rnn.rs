//! Fused LSTM and GRU cell kernels (gate nonlinearities in one pass), forward and backward.
