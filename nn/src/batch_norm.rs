//! Batch normalisation: folding the batch statistics recorded by train-mode
//! batch norms into the running buffers.
//!
//! A train-mode `batch_norm` op cannot write the running statistics itself
//! (parameters live outside the tape), so it pushes a `BnUpdate` onto
//! `tape.bn_updates`; after the forward pass the model's owner calls
//! [`fold_bn_updates`].

use autodiff::tape::BnUpdate;
use autodiff::Params;

/// PyTorch's BatchNorm momentum (spec §4.5).
pub const BN_MOMENTUM: f32 = 0.1;
/// PyTorch's BatchNorm eps (spec §4.5).
pub const BN_EPS: f32 = 1e-5;

/// running ← (1 − m)·running + m·batch for the mean and the (unbiased)
/// variance of every update, in recording order (a layer applied twice in
/// one forward pass updates twice, as in PyTorch).
///
/// # Panics
/// If an update's length differs from its buffers'.
#[track_caller]
pub fn fold_bn_updates(params: &mut Params, updates: &[BnUpdate], momentum: f32) {
    for u in updates {
        for (id, batch) in [
            (u.running_mean, &u.batch_mean),
            (u.running_var, &u.batch_var_unbiased),
        ] {
            let name = params.name(id).to_string();
            let run = params.get_mut(id).data_mut();
            assert_eq!(
                run.len(),
                batch.len(),
                "fold_bn_updates: `{name}` has {} entries, the batch statistic {}",
                run.len(),
                batch.len()
            );
            for (r, &b) in run.iter_mut().zip(batch.iter()) {
                *r = (1.0 - momentum) * *r + momentum * b;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use autodiff::Tensor;

    #[test]
    fn fold_applies_momentum_in_order() {
        let mut p = Params::new();
        let rm = p.add_buffer("bn.running_mean", Tensor::zeros(&[2]));
        let rv = p.add_buffer("bn.running_var", Tensor::ones(&[2]));
        let u = BnUpdate {
            running_mean: rm,
            running_var: rv,
            batch_mean: vec![1.0, -1.0],
            batch_var_unbiased: vec![3.0, 1.0],
        };
        fold_bn_updates(&mut p, &[u.clone(), u], 0.1);
        // 0 → 0.1 → 0.19;  1 → 1.2 → 1.38
        let m = p.get(rm).data();
        let v = p.get(rv).data();
        assert!(
            (m[0] - 0.19).abs() < 1e-6 && (m[1] + 0.19).abs() < 1e-6,
            "{m:?}"
        );
        assert!(
            (v[0] - 1.38).abs() < 1e-6 && (v[1] - 1.0).abs() < 1e-6,
            "{v:?}"
        );
    }
}
