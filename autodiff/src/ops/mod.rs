//! Op families. Each file holds one family's `XOp` enum (one variant per
//! op, with its parents and saved context), the `Tape` methods that record
//! them, and `backward`, which routes to a `backward_<op>` per variant.

pub mod conv;
pub mod elementwise;
pub mod loss;
pub mod matmul;
pub mod norm;
pub mod random;
pub mod reduce;
pub mod rnn;
pub mod shape;
pub mod testing;
