//! Deterministic reductions (sum, mean, max over an axis or everything) and the softmax family. Parallel sums use fixed chunks (`par::CHUNK`) combined in index order.
