//! The kernel policy: which GEMM and convolution kernels this process runs,
//! and the allocator setting, decided once per process.
//!
//! The kernels differ in summation order, so the same command on the same
//! seed follows another trajectory under another policy: a run records its
//! policy (`kernels.json` in the run folder) and a resume warns when it
//! differs. [`KernelPolicy::detect`] is the automatic choice for this CPU;
//! [`KernelPolicy::parse`] applies overrides written in a small grammar:
//!
//! ```text
//! auto                                   every family on its automatic choice
//! gemm=avx512,conv=im2col,cols=1         comma-separated KEY=VALUE overrides
//! ```
//!
//! | key | values | automatic choice |
//! | --- | --- | --- |
//! | `gemm` | `auto`, `faer`, `avx2`, `avx512` | `avx512` with AVX-512F, else `avx2` with AVX2 + FMA, else `faer` |
//! | `conv` | `auto`, `im2col`, `winograd`, `direct`, `winograd+direct` | Winograd for 3×3/1, and the direct 3×3/2 forward where `gemm` is `avx512` |
//! | `cols` | `auto` or a whole number ≥ 1 | [`crate::conv::GROUP_COLS`] columns per im2col GEMM |
//! | `malloc` | `auto`, `keep`, `system` | `keep` (freed memory stays in the heap) |
//! | `precision` | `auto`, `fp32`, `bf16`, `bf16-portable` | `fp32`; `auto` is `bf16` where the CPU has AVX512-BF16 |
//!
//! `precision=bf16` multiplies bf16 operands (rounded to nearest even when
//! packed) with f32 accumulation in every product of [`crate::matmul::gemm`]
//! whatever its size (linear layers, the im2col and Winograd-domain
//! convolution products, the LSTM/GRU input products) and in the LSTM/GRU
//! recurrent products with a packed A (those above
//! [`crate::matmul::SGEMM_MIN`]; smaller ones stay f32 in faer), on the
//! AVX512-BF16 kernel where the CPU has it and on the portable kernel (same
//! numerics, slow) where it does not (the CLI warns). The direct 3×3/2
//! forward multiplies bf16 pairs on the AVX512-BF16 kernel (the bits of the
//! bf16 im2col forward, [`crate::direct`]) and is off on the portable one.
//! The small recurrent products, reductions, normalisation, losses and the
//! optimiser stay f32. `gemm` still picks the f32 kernel; `gemm=faer` with
//! bf16 is refused (faer has no bf16 products).
//!
//! The process-wide policy is [`KernelPolicy::set`] once, before the first
//! kernel runs, or else [`KernelPolicy::detect`] on first use
//! ([`KernelPolicy::current`]). Kernels read the part they need as a
//! [`Kernels`] value; the entry points that take one explicitly
//! ([`crate::matmul::gemm_with`], [`crate::sgemm::sgemm_isa`],
//! [`crate::conv::Conv2dGeom::with_kernels`]) let tests run every variant
//! ([`Kernels::variants`]) in one process without touching the policy.
//!
//! To add a family: a field of [`Kernels`], its key in [`KernelPolicy::parse`]
//! and [`std::fmt::Display`], and its variants in [`Kernels::variants`].

use serde::{Deserialize, Serialize};
use std::fmt;
use std::sync::OnceLock;

/// Which GEMM kernel runs the products large enough for ours
/// ([`crate::matmul::uses_sgemm_with`]); the others always go to faer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Gemm {
    /// faer for every product (ours off).
    Faer,
    /// Our 6×16 AVX2 + FMA kernel.
    Avx2,
    /// Our 12×32 AVX-512F kernel.
    Avx512,
}

impl Gemm {
    /// The grammar's name.
    pub fn name(self) -> &'static str {
        match self {
            Gemm::Faer => "faer",
            Gemm::Avx2 => "avx2",
            Gemm::Avx512 => "avx512",
        }
    }

    /// Our register kernel for this choice (`None` for faer).
    pub fn isa(self) -> Option<crate::sgemm::Isa> {
        match self {
            Gemm::Faer => None,
            Gemm::Avx2 => Some(crate::sgemm::Isa::Avx2),
            Gemm::Avx512 => Some(crate::sgemm::Isa::Avx512),
        }
    }
}

/// The operand precision of the products our GEMM runs (module doc).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Precision {
    /// f32 operands (the default).
    #[default]
    #[serde(rename = "fp32")]
    Fp32,
    /// bf16 operands, f32 accumulation, on the AVX512-BF16 kernel.
    #[serde(rename = "bf16")]
    Bf16,
    /// The same on the portable kernel (any CPU; bit-identical results on
    /// inputs without denormals, far slower).
    #[serde(rename = "bf16-portable")]
    Bf16Portable,
}

impl Precision {
    /// The grammar's name.
    pub fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
            Precision::Bf16Portable => "bf16-portable",
        }
    }

    /// Whether products multiply bf16 operands.
    pub fn is_bf16(self) -> bool {
        self != Precision::Fp32
    }

    /// `bf16` on the kernel this CPU runs: AVX512-BF16 where it has it,
    /// else the portable one.
    pub fn bf16_for(cpu: &Cpu) -> Precision {
        if cpu.avx512f && cpu.avx512bf16 {
            Precision::Bf16
        } else {
            Precision::Bf16Portable
        }
    }
}

/// The kernel choices that change results (everything but the allocator):
/// small and `Copy`, carried by a [`crate::conv::Conv2dGeom`] and passed to
/// the `_with` / `_in` entry points.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Kernels {
    pub gemm: Gemm,
    /// Winograd F(2×2, 3×3) for the 3×3/1 convolutions it applies to.
    pub winograd: bool,
    /// The direct (im2col-free) forward of the 3×3/2 convolutions (AVX-512).
    pub direct: bool,
    /// Output columns an im2col GEMM gets at least ([`crate::conv::GROUP_COLS`]).
    pub conv_cols: usize,
    /// Operand precision of our GEMM's products (absent in a `kernels.json`
    /// written before it existed: fp32).
    #[serde(default)]
    pub precision: Precision,
}

/// [`set_precision_override`]'s value: 0 none, else 1 + the index of the
/// [`Precision`].
static PRECISION_OVERRIDE: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

/// Replaces the policy's precision in every later [`Kernels::current`], or
/// (`None`) stops doing so: for benches that time the f32 and bf16 variants
/// of one workload side by side in one process. Process-wide and not
/// scoped, so nothing that records a run or runs beside other work (the
/// `ether` binary, tests) calls it.
///
/// # Panics
/// If this CPU cannot execute the precision's kernel.
pub fn set_precision_override(p: Option<Precision>) {
    use std::sync::atomic::Ordering;
    let v = match p {
        None => 0,
        Some(p) => {
            assert!(
                p != Precision::Bf16 || crate::bf16::cpu_has_avx512bf16(),
                "set_precision_override(bf16): this CPU has no AVX512-BF16"
            );
            1 + p as u8
        }
    };
    PRECISION_OVERRIDE.store(v, Ordering::SeqCst);
}

impl Kernels {
    /// The kernels of the process-wide policy (with the precision of
    /// [`set_precision_override`] if one is set).
    pub fn current() -> Kernels {
        let mut k = KernelPolicy::current().kernels;
        match PRECISION_OVERRIDE.load(std::sync::atomic::Ordering::Relaxed) {
            0 => {}
            1 => k.precision = Precision::Fp32,
            2 => k.precision = Precision::Bf16,
            _ => k.precision = Precision::Bf16Portable,
        }
        k
    }

    /// Our register kernel for these choices: the bf16 kernel of
    /// `precision` when it is not fp32 (whatever `gemm`), else `gemm`'s
    /// (`None` for faer).
    pub fn isa(&self) -> Option<crate::sgemm::Isa> {
        match self.precision {
            Precision::Fp32 => self.gemm.isa(),
            Precision::Bf16 => Some(crate::sgemm::Isa::Avx512Bf16),
            Precision::Bf16Portable => Some(crate::sgemm::Isa::Bf16Portable),
        }
    }

    /// These choices with another precision.
    pub fn with_precision(self, precision: Precision) -> Kernels {
        Kernels { precision, ..self }
    }

    /// The automatic choice on a CPU with these features.
    pub fn auto(cpu: &Cpu) -> Kernels {
        let gemm = cpu.best_gemm();
        Kernels {
            gemm,
            winograd: true,
            direct: gemm == Gemm::Avx512,
            conv_cols: crate::conv::GROUP_COLS,
            precision: Precision::Fp32,
        }
    }

    /// The `conv` value naming the two convolution switches.
    pub fn conv_name(&self) -> &'static str {
        match (self.winograd, self.direct) {
            (false, false) => "im2col",
            (true, false) => "winograd",
            (false, true) => "direct",
            (true, true) => "winograd+direct",
        }
    }

    /// Every GEMM kernel this CPU can execute, fastest first.
    pub fn gemm_variants(cpu: &Cpu) -> Vec<Gemm> {
        let mut v = Vec::new();
        if cpu.runs(Gemm::Avx512) {
            v.push(Gemm::Avx512);
        }
        if cpu.runs(Gemm::Avx2) {
            v.push(Gemm::Avx2);
        }
        v.push(Gemm::Faer);
        v
    }

    /// Every combination of GEMM and convolution kernels this CPU can
    /// execute (the direct forward needs AVX-512F), at the automatic
    /// `conv_cols`: what the kernel tests loop over.
    pub fn variants(cpu: &Cpu) -> Vec<Kernels> {
        let mut v = Vec::new();
        for gemm in Self::gemm_variants(cpu) {
            for (winograd, direct) in [(false, false), (true, false), (false, true), (true, true)] {
                if direct && !cpu.avx512f {
                    continue;
                }
                v.push(Kernels {
                    gemm,
                    winograd,
                    direct,
                    conv_cols: crate::conv::GROUP_COLS,
                    precision: Precision::Fp32,
                });
            }
        }
        v
    }

    /// The bf16 precisions this CPU executes, hardware first.
    pub fn bf16_variants(cpu: &Cpu) -> Vec<Precision> {
        let mut v = Vec::new();
        if Precision::bf16_for(cpu) == Precision::Bf16 {
            v.push(Precision::Bf16);
        }
        v.push(Precision::Bf16Portable);
        v
    }
}

impl fmt::Display for Kernels {
    /// The grammar; `precision` only when it is not fp32, so f32 policies
    /// read as they did before the key existed.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "gemm={},conv={},cols={}",
            self.gemm.name(),
            self.conv_name(),
            self.conv_cols
        )?;
        if self.precision.is_bf16() {
            write!(f, ",precision={}", self.precision.name())?;
        }
        Ok(())
    }
}

/// Where freed memory goes (`ether::alloc`): no effect on results.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Malloc {
    /// glibc keeps freed blocks in the heap (no mmap per large buffer).
    Keep,
    /// glibc's defaults.
    System,
}

impl Malloc {
    pub fn name(self) -> &'static str {
        match self {
            Malloc::Keep => "keep",
            Malloc::System => "system",
        }
    }
}

/// The CPU a policy was detected on: its model name and the instruction
/// set extensions the kernels care about.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Cpu {
    /// `model name` of `/proc/cpuinfo` (`unknown` where it cannot be read).
    pub model: String,
    pub avx2: bool,
    pub fma: bool,
    pub avx512f: bool,
    pub avx512bw: bool,
    pub avx512dq: bool,
    pub avx512vl: bool,
    pub avx512vnni: bool,
    pub avx512bf16: bool,
}

impl Cpu {
    /// This machine's CPU.
    pub fn detect() -> Cpu {
        let model = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find_map(|l| l.strip_prefix("model name"))
                    .and_then(|r| r.split_once(':'))
                    .map(|(_, name)| name.trim().to_string())
            })
            .unwrap_or_else(|| "unknown".into());
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            Cpu {
                model,
                avx2: has!("avx2"),
                fma: has!("fma"),
                avx512f: has!("avx512f"),
                avx512bw: has!("avx512bw"),
                avx512dq: has!("avx512dq"),
                avx512vl: has!("avx512vl"),
                avx512vnni: has!("avx512vnni"),
                avx512bf16: has!("avx512bf16"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            Cpu {
                model,
                avx2: false,
                fma: false,
                avx512f: false,
                avx512bw: false,
                avx512dq: false,
                avx512vl: false,
                avx512vnni: false,
                avx512bf16: false,
            }
        }
    }

    /// Whether this CPU can execute a GEMM kernel.
    pub fn runs(&self, g: Gemm) -> bool {
        match g {
            Gemm::Faer => true,
            Gemm::Avx2 => self.avx2 && self.fma,
            Gemm::Avx512 => self.avx512f,
        }
    }

    /// The fastest GEMM kernel this CPU runs.
    pub fn best_gemm(&self) -> Gemm {
        if self.runs(Gemm::Avx512) {
            Gemm::Avx512
        } else if self.runs(Gemm::Avx2) {
            Gemm::Avx2
        } else {
            Gemm::Faer
        }
    }

    /// The extensions present, space-separated (`-` for none).
    pub fn features(&self) -> String {
        let all = [
            ("avx2", self.avx2),
            ("fma", self.fma),
            ("avx512f", self.avx512f),
            ("avx512bw", self.avx512bw),
            ("avx512dq", self.avx512dq),
            ("avx512vl", self.avx512vl),
            ("avx512vnni", self.avx512vnni),
            ("avx512bf16", self.avx512bf16),
        ];
        let on: Vec<&str> = all.iter().filter(|f| f.1).map(|f| f.0).collect();
        if on.is_empty() {
            "-".into()
        } else {
            on.join(" ")
        }
    }
}

/// Whether this CPU can execute a GEMM kernel (the cached feature test, no
/// policy involved: explicit kernel choices check it before they run).
pub fn cpu_runs(g: Gemm) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        match g {
            Gemm::Faer => true,
            Gemm::Avx2 => has!("avx2") && has!("fma"),
            Gemm::Avx512 => has!("avx512f"),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        g == Gemm::Faer
    }
}

/// The detected CPU plus the kernel choices (see the module doc).
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct KernelPolicy {
    pub cpu: Cpu,
    pub kernels: Kernels,
    pub malloc: Malloc,
}

/// A `--kernels` / `compute.kernels` string that does not parse, or asks for
/// a kernel this CPU cannot execute.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PolicyError(pub String);

impl fmt::Display for PolicyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for PolicyError {}

/// The keys of the grammar, for error messages.
const KEYS: &str = "gemm, conv, cols, malloc, precision";

static POLICY: OnceLock<KernelPolicy> = OnceLock::new();

impl KernelPolicy {
    /// The automatic choice on this machine.
    pub fn detect() -> KernelPolicy {
        Self::auto_for(Cpu::detect())
    }

    /// The automatic choice on a CPU.
    pub fn auto_for(cpu: Cpu) -> KernelPolicy {
        KernelPolicy {
            kernels: Kernels::auto(&cpu),
            cpu,
            malloc: Malloc::Keep,
        }
    }

    /// [`KernelPolicy::detect`] with the overrides of `spec` (module doc).
    ///
    /// # Errors
    /// A token that is not `KEY=VALUE` with a known key and value (the
    /// message names the token and lists the valid ones), a key given twice,
    /// or a kernel this CPU cannot execute.
    pub fn parse(spec: &str) -> Result<KernelPolicy, PolicyError> {
        Self::parse_for(Cpu::detect(), spec)
    }

    /// [`KernelPolicy::parse`] on a given CPU.
    ///
    /// # Errors
    /// As [`KernelPolicy::parse`].
    pub fn parse_for(cpu: Cpu, spec: &str) -> Result<KernelPolicy, PolicyError> {
        let err = |m: String| Err(PolicyError(format!("kernels {spec:?}: {m}")));
        let mut p = Self::auto_for(cpu);
        let spec_t = spec.trim();
        if spec_t.is_empty() || spec_t == "auto" {
            return Ok(p);
        }
        let (mut gemm, mut conv, mut cols, mut malloc, mut precision) =
            (None, None, None, None, None);
        for tok in spec_t.split(',').map(str::trim) {
            let Some((key, value)) = tok.split_once('=') else {
                return err(format!(
                    "{tok:?} is not KEY=VALUE (keys: {KEYS}; or the whole string `auto`)"
                ));
            };
            let (key, value) = (key.trim(), value.trim());
            let slot_taken = match key {
                "gemm" => gemm.replace(value).is_some(),
                "conv" => conv.replace(value).is_some(),
                "cols" => cols.replace(value).is_some(),
                "malloc" => malloc.replace(value).is_some(),
                "precision" => precision.replace(value).is_some(),
                _ => return err(format!("unknown key {key:?} in {tok:?} (keys: {KEYS})")),
            };
            if slot_taken {
                return err(format!("key {key:?} given twice"));
            }
        }
        if let Some(v) = gemm {
            let g = match v {
                "auto" => p.cpu.best_gemm(),
                "faer" => Gemm::Faer,
                "avx2" => Gemm::Avx2,
                "avx512" => Gemm::Avx512,
                _ => {
                    return err(format!(
                        "\"gemm={v}\": unknown GEMM kernel (valid: auto, faer, avx2, avx512)"
                    ))
                }
            };
            if !p.cpu.runs(g) {
                return err(format!(
                    "\"gemm={v}\": this CPU ({}; {}) cannot execute it",
                    p.cpu.model,
                    p.cpu.features()
                ));
            }
            p.kernels.gemm = g;
        }
        // `conv=auto` follows the GEMM choice: the direct forward where
        // `gemm` is avx512, as on a machine whose best kernel that is.
        p.kernels.direct = p.kernels.gemm == Gemm::Avx512;
        if let Some(v) = conv {
            let (w, d) = match v {
                "auto" => (true, p.kernels.gemm == Gemm::Avx512),
                "im2col" => (false, false),
                "winograd" => (true, false),
                "direct" => (false, true),
                "winograd+direct" => (true, true),
                _ => {
                    return err(format!(
                        "\"conv={v}\": unknown convolution choice \
                         (valid: auto, im2col, winograd, direct, winograd+direct)"
                    ))
                }
            };
            if d && !p.cpu.avx512f {
                return err(format!(
                    "\"conv={v}\": the direct 3x3/2 forward needs AVX-512F, which this CPU ({}) lacks",
                    p.cpu.model
                ));
            }
            p.kernels.winograd = w;
            p.kernels.direct = d;
        }
        if let Some(v) = cols {
            p.kernels.conv_cols = match v {
                "auto" => crate::conv::GROUP_COLS,
                _ => match v.parse::<usize>() {
                    Ok(c) if c >= 1 => c,
                    _ => {
                        return err(format!(
                            "\"cols={v}\": not a whole number >= 1 (valid: auto or 1, 2, ...)"
                        ))
                    }
                },
            };
        }
        if let Some(v) = malloc {
            p.malloc = match v {
                "auto" | "keep" => Malloc::Keep,
                "system" => Malloc::System,
                _ => {
                    return err(format!(
                        "\"malloc={v}\": unknown allocator setting (valid: auto, keep, system)"
                    ))
                }
            };
        }
        if let Some(v) = precision {
            p.kernels.precision = match v {
                "fp32" => Precision::Fp32,
                "auto" if p.kernels.gemm == Gemm::Faer => Precision::Fp32,
                "auto" => match Precision::bf16_for(&p.cpu) {
                    Precision::Bf16 => Precision::Bf16,
                    _ => Precision::Fp32,
                },
                "bf16" => Precision::bf16_for(&p.cpu),
                "bf16-portable" => Precision::Bf16Portable,
                _ => {
                    return err(format!(
                    "\"precision={v}\": unknown precision (valid: auto, fp32, bf16, bf16-portable)"
                ))
                }
            };
            if p.kernels.precision.is_bf16() && gemm == Some("faer") {
                return err(format!(
                    "\"precision={v}\" with \"gemm=faer\": faer has no bf16 products \
                     (drop gemm=faer, or use precision=fp32)"
                ));
            }
        }
        Ok(p)
    }

    /// `true` when `precision` is bf16 but this CPU lacks AVX512-BF16, so
    /// the portable kernel runs: what the CLI warns about.
    pub fn bf16_is_portable(&self) -> bool {
        self.kernels.precision == Precision::Bf16Portable
            && Precision::bf16_for(&self.cpu) != Precision::Bf16
    }

    /// The policy as the grammar writes it: `parse_for(cpu, &p.spec())`
    /// gives `p` back.
    pub fn spec(&self) -> String {
        format!("{},malloc={}", self.kernels, self.malloc.name())
    }

    /// Make `p` the process-wide policy. Call it before the first kernel
    /// runs; setting the policy that is already in force is a no-op.
    ///
    /// # Panics
    /// If another policy is already in force (set earlier, or detected by
    /// the first kernel that ran): the message names both.
    pub fn set(p: KernelPolicy) {
        if let Err(now) = Self::try_set(p.clone()) {
            panic!(
                "KernelPolicy::set({p}): the process already runs {now} \
                 (set earlier, or detected when the first kernel ran); set it once, before any kernel"
            );
        }
    }

    /// [`KernelPolicy::set`] that returns the policy in force instead of
    /// panicking when it differs from `p`.
    ///
    /// # Errors
    /// The policy already in force, when it is not `p`.
    pub fn try_set(p: KernelPolicy) -> Result<(), &'static KernelPolicy> {
        let now = POLICY.get_or_init(|| p.clone());
        if *now == p {
            Ok(())
        } else {
            Err(now)
        }
    }

    /// The process-wide policy ([`KernelPolicy::detect`] unless
    /// [`KernelPolicy::set`] came first).
    pub fn current() -> &'static KernelPolicy {
        POLICY.get_or_init(KernelPolicy::detect)
    }

    /// What differs between a recorded policy (`self`) and `other`, one
    /// phrase per difference; empty when they are the same.
    pub fn differences(&self, other: &KernelPolicy) -> Vec<String> {
        let mut d = Vec::new();
        if self.cpu != other.cpu {
            d.push(format!(
                "CPU {:?} [{}] vs {:?} [{}]",
                self.cpu.model,
                self.cpu.features(),
                other.cpu.model,
                other.cpu.features()
            ));
        }
        if self.kernels != other.kernels {
            d.push(format!("kernels {} vs {}", self.kernels, other.kernels));
        }
        if self.malloc != other.malloc {
            d.push(format!(
                "malloc={} vs malloc={}",
                self.malloc.name(),
                other.malloc.name()
            ));
        }
        d
    }
}

impl fmt::Display for KernelPolicy {
    /// One line: each family's choice, then the CPU and its features.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "gemm={} conv={} cols={} malloc={} precision={} on {} [{}]",
            self.kernels.gemm.name(),
            self.kernels.conv_name(),
            self.kernels.conv_cols,
            self.malloc.name(),
            self.kernels.precision.name(),
            self.cpu.model,
            self.cpu.features()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cpu(avx2: bool, avx512: bool) -> Cpu {
        Cpu {
            model: "test cpu".into(),
            avx2,
            fma: avx2,
            avx512f: avx512,
            avx512bw: avx512,
            avx512dq: avx512,
            avx512vl: avx512,
            avx512vnni: false,
            avx512bf16: false,
        }
    }

    #[test]
    fn auto_picks_the_best_kernel_per_cpu() {
        let k = |c| KernelPolicy::parse_for(c, "auto").unwrap().kernels;
        let z5 = k(cpu(true, true));
        assert_eq!(
            (z5.gemm, z5.winograd, z5.direct, z5.conv_cols),
            (Gemm::Avx512, true, true, 256)
        );
        let z3 = k(cpu(true, false));
        assert_eq!((z3.gemm, z3.winograd, z3.direct), (Gemm::Avx2, true, false));
        assert_eq!(k(cpu(false, false)).gemm, Gemm::Faer);
        assert_eq!(
            KernelPolicy::parse_for(cpu(true, true), "").unwrap(),
            KernelPolicy::auto_for(cpu(true, true))
        );
    }

    #[test]
    fn overrides_apply_and_round_trip_through_spec_and_json() {
        let c = cpu(true, true);
        let p = KernelPolicy::parse_for(c.clone(), " gemm=avx2 , cols=1,malloc=system").unwrap();
        // conv=auto follows the GEMM: no direct forward without avx512.
        assert_eq!(
            p.kernels,
            Kernels {
                gemm: Gemm::Avx2,
                winograd: true,
                direct: false,
                conv_cols: 1,
                precision: Precision::Fp32,
            }
        );
        assert_eq!(p.malloc, Malloc::System);
        assert_eq!(p.spec(), "gemm=avx2,conv=winograd,cols=1,malloc=system");
        for spec in [
            "gemm=faer,conv=im2col",
            "conv=direct",
            "conv=winograd+direct,gemm=avx2",
            "cols=7",
        ] {
            let p = KernelPolicy::parse_for(c.clone(), spec).unwrap();
            assert_eq!(KernelPolicy::parse_for(c.clone(), &p.spec()).unwrap(), p);
            let json = serde_json::to_string(&p).unwrap();
            assert_eq!(serde_json::from_str::<KernelPolicy>(&json).unwrap(), p);
        }
        let s = KernelPolicy::parse_for(c, "conv=im2col")
            .unwrap()
            .to_string();
        assert_eq!(
            s,
            "gemm=avx512 conv=im2col cols=256 malloc=keep precision=fp32 on test cpu \
             [avx2 fma avx512f avx512bw avx512dq avx512vl]"
        );
    }

    #[test]
    fn errors_name_the_token_and_the_valid_choices() {
        let e = |c: Cpu, s: &str| KernelPolicy::parse_for(c, s).unwrap_err().0;
        let c = cpu(true, true);
        let m = e(c.clone(), "gemm=avx3");
        assert!(
            m.contains("gemm=avx3") && m.contains("faer, avx2, avx512"),
            "{m}"
        );
        let m = e(c.clone(), "gemm=faer,blas=mkl");
        assert!(m.contains("\"blas\"") && m.contains(KEYS), "{m}");
        let m = e(c.clone(), "winograd");
        assert!(m.contains("\"winograd\" is not KEY=VALUE"), "{m}");
        let m = e(c.clone(), "conv=fft");
        assert!(
            m.contains("conv=fft") && m.contains("im2col, winograd, direct"),
            "{m}"
        );
        let m = e(c.clone(), "cols=0");
        assert!(m.contains("cols=0"), "{m}");
        let m = e(c.clone(), "malloc=jemalloc");
        assert!(m.contains("keep, system"), "{m}");
        let m = e(c, "gemm=faer,gemm=avx2");
        assert!(m.contains("given twice"), "{m}");
        let m = e(cpu(true, false), "gemm=avx512");
        assert!(m.contains("cannot execute"), "{m}");
        let m = e(cpu(true, false), "conv=direct");
        assert!(m.contains("AVX-512F"), "{m}");
        let m = e(cpu(false, false), "gemm=avx2");
        assert!(m.contains("cannot execute"), "{m}");
    }

    #[test]
    fn precision_parses_per_cpu_and_round_trips() {
        let mut z5 = cpu(true, true);
        z5.avx512bf16 = true;
        let prec = |c: &Cpu, s: &str| {
            KernelPolicy::parse_for(c.clone(), s)
                .unwrap()
                .kernels
                .precision
        };
        // fp32 stays the default; auto is bf16 only with the instructions.
        assert_eq!(prec(&z5, "auto"), Precision::Fp32);
        assert_eq!(prec(&z5, "precision=auto"), Precision::Bf16);
        assert_eq!(prec(&cpu(true, true), "precision=auto"), Precision::Fp32);
        assert_eq!(prec(&z5, "precision=bf16"), Precision::Bf16);
        // bf16 without AVX512-BF16: the portable kernel, flagged for a warning.
        let p = KernelPolicy::parse_for(cpu(true, true), "precision=bf16").unwrap();
        assert_eq!(p.kernels.precision, Precision::Bf16Portable);
        assert!(p.bf16_is_portable());
        let p = KernelPolicy::parse_for(z5.clone(), "precision=bf16-portable").unwrap();
        assert!(!p.bf16_is_portable(), "asked for explicitly on a bf16 CPU");
        assert_eq!(
            prec(&cpu(false, false), "precision=bf16"),
            Precision::Bf16Portable
        );
        assert_eq!(
            KernelPolicy::parse_for(cpu(false, false), "precision=bf16")
                .unwrap()
                .kernels
                .isa(),
            Some(crate::sgemm::Isa::Bf16Portable),
            "bf16 runs our portable kernel even where the f32 GEMM is faer"
        );
        // The spec names precision only when it is not fp32, and round-trips.
        let p = KernelPolicy::parse_for(z5.clone(), "precision=bf16,conv=im2col").unwrap();
        assert_eq!(
            p.spec(),
            "gemm=avx512,conv=im2col,cols=256,precision=bf16,malloc=keep"
        );
        assert_eq!(KernelPolicy::parse_for(z5.clone(), &p.spec()).unwrap(), p);
        let json = serde_json::to_string(&p).unwrap();
        assert!(json.contains("\"precision\":\"bf16\""), "{json}");
        assert_eq!(serde_json::from_str::<KernelPolicy>(&json).unwrap(), p);
        assert!(p.to_string().contains("precision=bf16 on test cpu"), "{p}");
        // A kernels.json from before the key reads as fp32.
        let old = json.replace(",\"precision\":\"bf16\"", "");
        assert_eq!(
            serde_json::from_str::<KernelPolicy>(&old)
                .unwrap()
                .kernels
                .precision,
            Precision::Fp32
        );
        let e = |s: &str| KernelPolicy::parse_for(z5.clone(), s).unwrap_err().0;
        let m = e("precision=fp16");
        assert!(
            m.contains("precision=fp16") && m.contains("fp32, bf16, bf16-portable"),
            "{m}"
        );
        let m = e("gemm=faer,precision=bf16");
        assert!(m.contains("faer has no bf16"), "{m}");
        assert_eq!(prec(&z5, "gemm=faer,precision=auto"), Precision::Fp32);
    }

    #[test]
    fn the_detected_policy_is_fp32() {
        // Tests (gradient checks included) run on the detected policy: f32.
        assert_eq!(KernelPolicy::detect().kernels.precision, Precision::Fp32);
        assert_eq!(KernelPolicy::current().kernels.precision, Precision::Fp32);
    }

    #[test]
    fn variants_cover_what_the_cpu_runs() {
        let names = |c: &Cpu| -> Vec<String> {
            Kernels::variants(c).iter().map(|k| k.to_string()).collect()
        };
        let z5 = names(&cpu(true, true));
        assert_eq!(z5.len(), 12, "{z5:?}");
        assert!(z5.contains(&"gemm=avx512,conv=winograd+direct,cols=256".to_string()));
        assert!(z5.contains(&"gemm=faer,conv=direct,cols=256".to_string()));
        let z3 = names(&cpu(true, false));
        assert_eq!(z3.len(), 4, "{z3:?}");
        assert!(z3
            .iter()
            .all(|n| !n.contains("avx512") && !n.contains("direct")));
        assert_eq!(names(&cpu(false, false)).len(), 2);
    }

    #[test]
    fn differences_name_cpu_and_kernels() {
        let a = KernelPolicy::auto_for(cpu(true, true));
        assert!(a.differences(&a).is_empty());
        let b = KernelPolicy::parse_for(cpu(true, true), "gemm=faer").unwrap();
        let d = a.differences(&b);
        assert_eq!(d.len(), 1);
        assert!(
            d[0].contains("gemm=avx512") && d[0].contains("gemm=faer"),
            "{d:?}"
        );
        let c = KernelPolicy::auto_for(cpu(true, false));
        assert_eq!(a.differences(&c).len(), 2);
    }

    #[test]
    fn setting_another_policy_after_the_first_panics_naming_both() {
        // The unit tests run on the detected policy; setting it again is a no-op.
        let now = KernelPolicy::current().clone();
        KernelPolicy::set(now.clone());
        let mut other = now.clone();
        other.kernels.conv_cols += 1;
        let e = std::panic::catch_unwind(|| KernelPolicy::set(other.clone())).unwrap_err();
        let m = e.downcast_ref::<String>().expect("a formatted message");
        assert!(
            m.contains(&other.to_string()) && m.contains(&now.to_string()),
            "{m}"
        );
        assert_eq!(
            *KernelPolicy::current(),
            now,
            "the failed set changed nothing"
        );
    }
}
