//! Batch normalisation (1-d and 2-d, train and eval) and FiLM kernels, forward and backward, in as few passes over memory as possible.
