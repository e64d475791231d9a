//! Gradient checks of the shape family (reshape, permute, concat, narrow,
//! index_select, gather, embedding, broadcast_to) and property tests of
//! their round trips.

use crate::common::gradcheck;
use autodiff::{Tape, Tensor};
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn rnd(shape: &[usize], seed: u64) -> Tensor {
    Tensor::uniform(shape, -1.0, 1.0, &mut ChaCha8Rng::seed_from_u64(seed))
}

#[test]
fn reshape_and_permute() {
    let x = rnd(&[2, 3, 4], 1);
    gradcheck("reshape", [x.clone()], |t, _, v| t.reshape(v[0], &[4, 6]));
    gradcheck("reshape to-scalar-like", [rnd(&[1, 1], 2)], |t, _, v| {
        t.reshape(v[0], &[])
    });
    for axes in [[2, 0, 1], [1, 0, 2], [0, 2, 1], [2, 1, 0]] {
        gradcheck(&format!("permute {axes:?}"), [x.clone()], |t, _, v| {
            t.permute(v[0], &axes)
        });
    }
}

#[test]
fn concat_and_narrow() {
    let parts = [rnd(&[2, 1, 3], 3), rnd(&[2, 4, 3], 4), rnd(&[2, 2, 3], 5)];
    gradcheck("concat axis=1", parts.clone(), |t, _, v| t.concat(v, 1));
    let parts0 = [rnd(&[1, 3], 6), rnd(&[2, 3], 7)];
    gradcheck("concat axis=0", parts0.clone(), |t, _, v| t.concat(v, 0));
    let parts2 = [rnd(&[2, 3], 8), rnd(&[2, 2], 9)];
    gradcheck("concat axis=last", parts2.clone(), |t, _, v| t.concat(v, 1));
    // The same Var twice: both slices accumulate into one gradient.
    gradcheck("concat same-var", [rnd(&[2, 3], 10)], |t, _, v| {
        t.concat(&[v[0], v[0]], 0)
    });
    let x = rnd(&[3, 5, 2], 11);
    for (axis, start, len) in [(0, 1, 2), (1, 2, 3), (2, 1, 1), (1, 0, 5)] {
        gradcheck(
            &format!("narrow axis={axis} {start}+{len}"),
            [x.clone()],
            move |t, _, v| t.narrow(v[0], axis, start, len),
        );
    }
}

#[test]
fn index_select_and_gather_with_repeats() {
    let x = rnd(&[4, 3], 12);
    gradcheck("index_select axis=0", [x.clone()], |t, _, v| {
        t.index_select(v[0], 0, &[3, 0, 3, 3, 1])
    });
    gradcheck("index_select axis=1", [x.clone()], |t, _, v| {
        t.index_select(v[0], 1, &[2, 2, 0])
    });
    // Q-value style: one action per row, out [4, 1].
    gradcheck("gather axis=1", [x.clone()], |t, _, v| {
        t.gather(v[0], 1, &[2, 0, 1, 1])
    });
    gradcheck("gather axis=1 repeats", [x.clone()], |t, _, v| {
        t.gather(v[0], 1, &[2, 2, 0, 1, 1, 1, 0, 0])
    });
    gradcheck("gather axis=0", [x], |t, _, v| {
        t.gather(v[0], 0, &[3, 0, 3, 1, 1, 2])
    });
    let y = rnd(&[2, 3, 4], 13);
    gradcheck("gather axis=1 3d", [y], |t, _, v| {
        t.gather(v[0], 1, &[0, 1, 2, 0, 2, 2, 1, 0])
    });
}

#[test]
fn embedding_with_and_without_padding() {
    let table = rnd(&[5, 3], 14);
    let ids = [4, 0, 2, 4, 1, 0];
    gradcheck("embedding", [table.clone()], |t, _, v| {
        t.embedding(v[0], &ids, None)
    });
    gradcheck("embedding padding", [table.clone()], |t, _, v| {
        t.embedding(v[0], &ids, Some(0))
    });
    let mut t = Tape::new();
    let tv = t.input_with_grad(table);
    let e = t.embedding(tv, &ids, Some(0));
    // Padding ids give zero rows even though the table row is not zero.
    assert!(t.value(e).data()[3..6].iter().all(|&v| v == 0.0));
    let s = t.sum_all(e);
    let g = t.backward(s);
    let g = g.leaf(tv).expect("grad");
    assert_eq!(&g.data()[0..3], &[0.0; 3], "padding row got a gradient");
    assert_eq!(&g.data()[12..15], &[2.0; 3], "id 4 used twice");
}

#[test]
fn broadcast_to_every_pattern() {
    for (i, (from, to)) in [
        (vec![1, 3, 1], vec![2, 3, 4]),
        (vec![2, 1], vec![2, 5]),
        (vec![1, 1], vec![3, 2]),
        (vec![3], vec![3]),
    ]
    .into_iter()
    .enumerate()
    {
        let x = rnd(&from, 20 + i as u64);
        gradcheck(&format!("broadcast_to {from:?}->{to:?}"), [x], |t, _, v| {
            t.broadcast_to(v[0], &to)
        });
    }
}

#[test]
#[should_panic(expected = "narrow: 2..5 out of range for axis 1 of [2, 4]")]
fn narrow_checks_its_range() {
    let mut t = Tape::new();
    let x = t.input(Tensor::zeros(&[2, 4]));
    let _ = t.narrow(x, 1, 2, 3);
}

#[test]
#[should_panic(expected = "gather: index 3 out of range for axis 1 of [2, 3]")]
fn gather_checks_its_indices() {
    let mut t = Tape::new();
    let x = t.input(Tensor::zeros(&[2, 3]));
    let _ = t.gather(x, 1, &[0, 3]);
}

fn shape_strategy() -> impl Strategy<Value = Vec<usize>> {
    prop::collection::vec(1usize..4, 1..5)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// permute then the inverse permutation is the identity, forward and backward.
    #[test]
    fn permute_round_trip(shape in shape_strategy(), seed in 0u64..1000) {
        let r = shape.len();
        let mut axes: Vec<usize> = (0..r).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rand::seq::SliceRandom::shuffle(&mut axes[..], &mut rng);
        let mut inv = vec![0; r];
        for (i, &a) in axes.iter().enumerate() {
            inv[a] = i;
        }
        let x = rnd(&shape, seed);
        let mut t = Tape::new();
        let v = t.input_with_grad(x.clone());
        let p = t.permute(v, &axes);
        let back = t.permute(p, &inv);
        prop_assert_eq!(t.value(back), &x);
        let w = rnd(&shape, seed + 1);
        let g = t.backward_with(back, w.clone());
        prop_assert_eq!(g.leaf(v).expect("grad"), &w);
    }

    /// reshape round trip keeps data; broadcast_to then summing back over the
    /// broadcast dims multiplies by the repeat count.
    #[test]
    fn reshape_and_broadcast_round_trip(shape in shape_strategy(), mask in 0u32..16, seed in 0u64..1000) {
        let x = rnd(&shape, seed);
        let n: usize = shape.iter().product();
        let mut t = Tape::new();
        let v = t.input_with_grad(x.clone());
        let flat = t.reshape(v, &[n]);
        let back = t.reshape(flat, &shape);
        prop_assert_eq!(t.value(back), &x);
        // Broadcast some dims (those set in `mask`) up from size 1.
        let small: Vec<usize> = shape.iter().enumerate()
            .map(|(d, &s)| if mask >> d & 1 == 1 { 1 } else { s }).collect();
        let xs = rnd(&small, seed + 2);
        let vs = t.input_with_grad(xs.clone());
        let b = t.broadcast_to(vs, &shape);
        let reps = (n / small.iter().product::<usize>()) as f32;
        let g = t.backward_with(b, Tensor::ones(&shape));
        let gs = g.leaf(vs).expect("grad");
        prop_assert!(gs.data().iter().all(|&v| v == reps));
        // broadcast_to agrees with the tensor crate's definition.
        prop_assert_eq!(t.value(b), &xs.broadcast_to(&shape));
    }
}
