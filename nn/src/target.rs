//! Target networks: Polyak soft update and hard copy between two [`Params`]
//! that hold the same names (a learner and its target built by the same
//! model code).
//!
//! Parameters are matched by name, not by id, so the two stores may have
//! been built in different orders. Buffers (BatchNorm running statistics)
//! follow [`Buffers`]: the spec's target network (§3.1) keeps its own running
//! statistics, i.e. [`Buffers::Keep`].

use autodiff::{ParamId, ParamKind, Params};

/// What happens to the target's buffers (BN running mean / var).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Buffers {
    /// Leave the target's buffers alone (spec §3.1: "BN running stats of the
    /// target are not copied").
    Keep,
    /// Copy the source's buffers verbatim (in a soft update too: running
    /// statistics are not averaged).
    Copy,
}

/// Target entries paired with the source entry of the same name.
#[track_caller]
fn pairs(target: &Params, source: &Params) -> Vec<(ParamId, ParamId)> {
    assert_eq!(
        target.len(),
        source.len(),
        "target update: target has {} entries, source {}",
        target.len(),
        source.len()
    );
    target
        .ids()
        .map(|t| {
            let name = target.name(t);
            let s = source
                .id(name)
                .unwrap_or_else(|| panic!("target update: `{name}` is not in the source"));
            assert_eq!(
                target.kind(t),
                source.kind(s),
                "target update: `{name}` is a parameter in one store and a buffer in the other"
            );
            assert_eq!(
                target.get(t).shape(),
                source.get(s).shape(),
                "target update: `{name}` has shape {:?} in the target, {:?} in the source",
                target.get(t).shape(),
                source.get(s).shape()
            );
            (t, s)
        })
        .collect()
}

/// Polyak averaging θ̄ ← (1 − τ)·θ̄ + τ·θ of every trainable parameter;
/// buffers as `buffers` says.
///
/// # Panics
/// If the two stores do not hold the same names, kinds and shapes, or τ is
/// outside [0, 1].
#[track_caller]
pub fn soft_update(target: &mut Params, source: &Params, tau: f32, buffers: Buffers) {
    assert!(
        (0.0..=1.0).contains(&tau),
        "soft_update: tau {tau} outside [0, 1]"
    );
    for (t, s) in pairs(target, source) {
        match target.kind(t) {
            ParamKind::Trainable => {
                let src = source.get(s).data();
                tensor::par::pieces_zip(target.get_mut(t).data_mut(), src, |d, s| {
                    for (a, &b) in d.iter_mut().zip(s) {
                        *a = (1.0 - tau) * *a + tau * b;
                    }
                });
            }
            ParamKind::Buffer => {
                if buffers == Buffers::Copy {
                    let src = source.get(s).data();
                    target.get_mut(t).data_mut().copy_from_slice(src);
                }
            }
        }
    }
}

/// θ̄ ← θ for every trainable parameter; buffers as `buffers` says.
///
/// # Panics
/// If the two stores do not hold the same names, kinds and shapes.
#[track_caller]
pub fn hard_update(target: &mut Params, source: &Params, buffers: Buffers) {
    for (t, s) in pairs(target, source) {
        if target.kind(t) == ParamKind::Trainable || buffers == Buffers::Copy {
            let src = source.get(s).data();
            target.get_mut(t).data_mut().copy_from_slice(src);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use autodiff::Tensor;
    use tensor::par::ELEMENTWISE_MIN;

    fn store(w: f32, rm: f32, reversed: bool) -> Params {
        let mut p = Params::new();
        let add_w = |p: &mut Params| p.add("w", Tensor::full(&[2], w));
        let add_b = |p: &mut Params| p.add_buffer("bn.running_mean", Tensor::full(&[2], rm));
        if reversed {
            add_b(&mut p);
            add_w(&mut p);
        } else {
            add_w(&mut p);
            add_b(&mut p);
        }
        p
    }

    #[test]
    fn soft_update_averages_parameters_and_keeps_buffers() {
        let mut tgt = store(0.0, 5.0, false);
        let src = store(1.0, 9.0, true);
        soft_update(&mut tgt, &src, 0.25, Buffers::Keep);
        let w = tgt.id("w").unwrap();
        let rm = tgt.id("bn.running_mean").unwrap();
        assert_eq!(tgt.get(w).data(), &[0.25, 0.25]);
        assert_eq!(tgt.get(rm).data(), &[5.0, 5.0]);
        soft_update(&mut tgt, &src, 0.5, Buffers::Copy);
        assert_eq!(tgt.get(w).data(), &[0.625, 0.625]);
        assert_eq!(tgt.get(rm).data(), &[9.0, 9.0]);
    }

    #[test]
    fn hard_update_copies_parameters_only_when_asked() {
        let mut tgt = store(0.0, 5.0, false);
        let src = store(1.0, 9.0, true);
        hard_update(&mut tgt, &src, Buffers::Keep);
        assert_eq!(tgt.get(tgt.id("w").unwrap()).data(), &[1.0, 1.0]);
        assert_eq!(
            tgt.get(tgt.id("bn.running_mean").unwrap()).data(),
            &[5.0, 5.0]
        );
        hard_update(&mut tgt, &src, Buffers::Copy);
        assert_eq!(
            tgt.get(tgt.id("bn.running_mean").unwrap()).data(),
            &[9.0, 9.0]
        );
    }

    #[test]
    #[should_panic(expected = "is not in the source")]
    fn mismatched_names_panic() {
        let mut tgt = store(0.0, 5.0, false);
        let mut src = Params::new();
        src.add("v", Tensor::zeros(&[2]));
        src.add_buffer("bn.running_mean", Tensor::zeros(&[2]));
        hard_update(&mut tgt, &src, Buffers::Keep);
    }

    /// A parameter large enough to be mixed in parallel pieces: the same bits
    /// as the per-element formula, on 1 and 2 threads.
    #[test]
    fn parallel_soft_update_matches_the_formula_bit_for_bit() {
        let n = ELEMENTWISE_MIN + 777;
        let a: Vec<f32> = (0..n).map(|i| (i % 101) as f32 * 0.03).collect();
        let b: Vec<f32> = (0..n).map(|i| (i % 89) as f32 * -0.07).collect();
        let tau = 4e-4f32;
        let want: Vec<f32> = a
            .iter()
            .zip(&b)
            .map(|(&x, &y)| (1.0 - tau) * x + tau * y)
            .collect();
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let got = pool.install(|| {
                let (mut tgt, mut src) = (Params::new(), Params::new());
                let t = tgt.add("w", Tensor::from_vec(&[n], a.clone()));
                src.add("w", Tensor::from_vec(&[n], b.clone()));
                soft_update(&mut tgt, &src, tau, Buffers::Keep);
                tgt.get(t).data().to_vec()
            });
            let same = got
                .iter()
                .zip(&want)
                .all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same, "{threads} thread(s): differs from the formula");
        }
    }
}
