//! `nn` — layers, optimisers and checkpoints on the `autodiff` tape.
//!
//! A layer is `struct X` + `struct XConfig` (serde) + `X::new(&cfg, &mut
//! params, "prefix", &mut rng)` registering dotted parameter names, and a
//! `forward(&self, tape, params, x) -> Var`. Recurrent cells add
//! `zero_state(batch)` and `step(...)`.
