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

/// The kernel choices that change results (everything but the allocator):
/// small and `Copy`, carried by a [`crate::conv::Conv2dGeom`] and passed to
/// the `_with` entry points.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Kernels {
    pub gemm: Gemm,
    /// Winograd F(2×2, 3×3) for the 3×3/1 convolutions it applies to.
    pub winograd: bool,
    /// The direct (im2col-free) forward of the 3×3/2 convolutions (AVX-512).
    pub direct: bool,
    /// Output columns an im2col GEMM gets at least ([`crate::conv::GROUP_COLS`]).
    pub conv_cols: usize,
}

impl Kernels {
    /// The kernels of the process-wide policy.
    pub fn current() -> Kernels {
        KernelPolicy::current().kernels
    }

    /// The automatic choice on a CPU with these features.
    pub fn auto(cpu: &Cpu) -> Kernels {
        let gemm = cpu.best_gemm();
        Kernels {
            gemm,
            winograd: true,
            direct: gemm == Gemm::Avx512,
            conv_cols: crate::conv::GROUP_COLS,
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
                });
            }
        }
        v
    }
}

impl fmt::Display for Kernels {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "gemm={},conv={},cols={}",
            self.gemm.name(),
            self.conv_name(),
            self.conv_cols
        )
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
const KEYS: &str = "gemm, conv, cols, malloc";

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
        let (mut gemm, mut conv, mut cols, mut malloc) = (None, None, None, None);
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
        Ok(p)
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
            "gemm={} conv={} cols={} malloc={} on {} [{}]",
            self.kernels.gemm.name(),
            self.kernels.conv_name(),
            self.kernels.conv_cols,
            self.malloc.name(),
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
                conv_cols: 1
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
            "gemm=avx512 conv=im2col cols=256 malloc=keep on test cpu \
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
