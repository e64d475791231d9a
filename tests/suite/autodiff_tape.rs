//! Tape mechanics: detach, no-grad recording, one leaf per parameter, buffers.
//! (Pool reuse after `clear()` is tested in autodiff/src/ops/elementwise.rs.)

use autodiff::{Op, Params, Tape, Tensor};

#[test]
fn detach_blocks_the_gradient() {
    // f(x) = x·x + detach(x)·x  ⇒  df/dx = 2x + x = 3x (not 4x).
    let mut t = Tape::new();
    let x = t.input_with_grad(Tensor::from_vec(&[3], vec![1.0, -2.0, 0.5]));
    let d = t.detach(x);
    assert!(!t.requires_grad(d));
    let a = t.mul(x, x);
    let b = t.mul(d, x);
    let s = t.add(a, b);
    let l = t.sum_all(s);
    let g = t.backward(l);
    assert_eq!(g.leaf(x).unwrap().data(), &[3.0, -6.0, 1.5]);
}

#[test]
fn no_grad_tape_saves_no_context() {
    let mut p = Params::new();
    let w = p.add("w", Tensor::ones(&[2, 2]));
    let mut t = Tape::no_grad();
    let x = t.input(Tensor::ones(&[1, 2]));
    let wv = t.param(&p, w);
    let y = t.linear(x, wv, None);
    let z = t.relu(y);
    for v in [wv, y, z] {
        assert!(!t.requires_grad(v));
        assert!(matches!(t.node(v).op, Op::Leaf));
    }
    assert_eq!(t.value(z).data(), &[2.0, 2.0]);
}

#[test]
fn a_parameter_used_twice_has_one_leaf_and_accumulates() {
    let mut p = Params::new();
    let w = p.add("w", Tensor::from_vec(&[1, 1], vec![3.0]));
    let buf = p.add_buffer("running", Tensor::from_vec(&[1, 1], vec![5.0]));
    let mut t = Tape::new();
    let x = t.input(Tensor::from_vec(&[1, 1], vec![2.0]));
    let w1 = t.param(&p, w);
    let w2 = t.param(&p, w);
    assert_eq!(w1, w2);
    let bv = t.param(&p, buf);
    assert!(!t.requires_grad(bv));
    // y = (x·w)·w + b·w  ⇒  dy/dw = 2xw + b = 12 + 5.
    let h = t.matmul(x, w1);
    let y1 = t.matmul(h, w2);
    let y2 = t.matmul(bv, w1);
    let y = t.add(y1, y2);
    let l = t.sum_all(y);
    let g = t.backward(l);
    assert_eq!(g.param(w).unwrap().data(), &[17.0]);
    assert!(g.param(buf).is_none());
}
