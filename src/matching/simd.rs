//! Which SIMD instructions the matcher's kernels may use: detected once from the CPU, and capped
//! by `SENSLOC_SIMD` (or [`set_cap`]) so that the portable paths can be run and timed on a CPU
//! that has more (`avx2` on an AVX-512 machine behaves like an AMD Zen 2/3).
//!
//! The cap covers this crate's kernels only: ONNX Runtime and faer pick their own instructions
//! (faer is built for AVX2+FMA at most). The caps are named for x86; on aarch64 every cap above
//! `baseline` allows the NEON dot product (`sdot`), and `baseline` leaves the portable bodies.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

/// The most a kernel may use, from least to most.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Cap {
    /// No explicit SIMD: the portable bodies as the compiler vectorises them for the target's
    /// baseline (SSE2 on x86_64, NEON on aarch64).
    Baseline,
    /// AVX2 and FMA (AMD Zen 2/3, Intel Haswell to Comet Lake).
    Avx2,
    /// AVX2, FMA and AVX-VNNI's 256-bit `vpdpbusd` (Intel Alder Lake and later cores).
    Avx2Vnni,
    /// Everything the CPU has, AVX-512 included.
    Native,
}

impl Cap {
    pub const ALLOWED: &'static str = "native, avx2-vnni, avx2, baseline";

    pub fn name(self) -> &'static str {
        match self {
            Cap::Baseline => "baseline",
            Cap::Avx2 => "avx2",
            Cap::Avx2Vnni => "avx2-vnni",
            Cap::Native => "native",
        }
    }

    fn from_u8(v: u8) -> Cap {
        [Cap::Baseline, Cap::Avx2, Cap::Avx2Vnni, Cap::Native][(v as usize).min(3)]
    }
}

impl std::str::FromStr for Cap {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        [Cap::Native, Cap::Avx2Vnni, Cap::Avx2, Cap::Baseline]
            .into_iter()
            .find(|c| c.name() == s.trim().to_ascii_lowercase())
            .ok_or_else(|| format!("SIMD cap {s:?} is not one of: {}", Cap::ALLOWED))
    }
}

/// Instruction sets the kernels use (detected ∧ allowed by the cap).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Isa {
    pub avx2_fma: bool,
    pub avx_vnni: bool,
    pub avx512f: bool,
    pub avx512_vnni: bool,
    pub avx512_bf16: bool,
    /// aarch64 Advanced SIMD (always there on aarch64; the portable bodies use it).
    pub neon: bool,
    /// aarch64 FEAT_DotProd (`sdot`): the int8 product.
    pub neon_dotprod: bool,
}

impl Isa {
    /// Short list for logs and benchmark headers, e.g. "AVX2+FMA, AVX-VNNI".
    pub fn describe(&self) -> String {
        let mut v = Vec::new();
        if self.avx512f {
            let mut s = "AVX-512F".to_string();
            if self.avx512_vnni {
                s.push_str("+VNNI");
            }
            if self.avx512_bf16 {
                s.push_str("+BF16");
            }
            v.push(s);
        }
        if self.avx2_fma {
            v.push("AVX2+FMA".to_string());
        }
        if self.avx_vnni {
            v.push("AVX-VNNI".to_string());
        }
        if self.neon {
            v.push(if self.neon_dotprod { "NEON+dotprod" } else { "NEON" }.to_string());
        }
        if v.is_empty() {
            v.push(format!("baseline {}", std::env::consts::ARCH));
        }
        v.join(", ")
    }

    fn capped(self, cap: Cap) -> Isa {
        let mut o = self;
        if cap < Cap::Native {
            (o.avx512f, o.avx512_vnni, o.avx512_bf16) = (false, false, false);
        }
        if cap < Cap::Avx2Vnni {
            o.avx_vnni = false;
        }
        if cap < Cap::Avx2 {
            o.avx2_fma = false;
            o.avx_vnni = false;
            o.neon_dotprod = false;
        }
        o
    }
}

fn detected() -> Isa {
    static D: OnceLock<Isa> = OnceLock::new();
    *D.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            let avx2_fma = has!("avx2") && has!("fma");
            let avx512f = has!("avx512f");
            Isa {
                avx2_fma,
                avx_vnni: avx2_fma && has!("avxvnni"),
                avx512f,
                avx512_vnni: avx512f && has!("avx512vnni"),
                avx512_bf16: avx512f && has!("avx512bf16"),
                ..Isa::default()
            }
        }
        #[cfg(target_arch = "aarch64")]
        {
            Isa { neon: true, neon_dotprod: std::arch::is_aarch64_feature_detected!("dotprod"), ..Isa::default() }
        }
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        {
            Isa::default()
        }
    })
}

/// 0 = not set yet; otherwise Cap as u8 + 1.
static CAP: AtomicU8 = AtomicU8::new(0);

/// The cap from `SENSLOC_SIMD` (unset: native); an invalid value is an error naming the allowed ones.
pub fn cap_from_env() -> Result<Cap, String> {
    match std::env::var("SENSLOC_SIMD") {
        Ok(v) if !v.trim().is_empty() => v.parse().map_err(|e| format!("SENSLOC_SIMD: {e}")),
        _ => Ok(Cap::Native),
    }
}

/// The cap in force: [`set_cap`]'s, else `SENSLOC_SIMD`'s (an invalid value counts as native
/// here; the command line refuses it at start).
pub fn cap() -> Cap {
    match CAP.load(Ordering::Relaxed) {
        0 => {
            let c = cap_from_env().unwrap_or(Cap::Native);
            CAP.store(c as u8 + 1, Ordering::Relaxed);
            c
        }
        v => Cap::from_u8(v - 1),
    }
}

/// Caps the kernels from now on (benchmarks and tests compare paths with it).
pub fn set_cap(c: Cap) {
    CAP.store(c as u8 + 1, Ordering::Relaxed);
}

/// What the kernels may use now.
pub fn isa() -> Isa {
    detected().capped(cap())
}

/// What the CPU has, before the cap.
pub fn detected_isa() -> Isa {
    detected()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn caps_only_remove() {
        let all = Isa { avx2_fma: true, avx_vnni: true, avx512f: true, avx512_vnni: true, avx512_bf16: true, ..Isa::default() };
        assert_eq!(all.capped(Cap::Native), all);
        let v = all.capped(Cap::Avx2Vnni);
        assert!(v.avx2_fma && v.avx_vnni && !v.avx512f && !v.avx512_vnni && !v.avx512_bf16);
        let a = all.capped(Cap::Avx2);
        assert!(a.avx2_fma && !a.avx_vnni && !a.avx512f);
        assert_eq!(all.capped(Cap::Baseline), Isa::default());
        assert_eq!(Isa::default().capped(Cap::Native), Isa::default());
        assert_eq!(a.describe(), "AVX2+FMA");
        assert_eq!(all.describe(), "AVX-512F+VNNI+BF16, AVX2+FMA, AVX-VNNI");
        let arm = Isa { neon: true, neon_dotprod: true, ..Isa::default() };
        assert_eq!(arm.capped(Cap::Avx2), arm);
        assert_eq!(arm.capped(Cap::Baseline), Isa { neon: true, ..Isa::default() });
        assert_eq!(arm.describe(), "NEON+dotprod");
    }

    #[test]
    fn parses_names() {
        assert_eq!("avx2".parse::<Cap>(), Ok(Cap::Avx2));
        assert_eq!(" AVX2-VNNI ".parse::<Cap>(), Ok(Cap::Avx2Vnni));
        let e = "sse9".parse::<Cap>().unwrap_err();
        assert!(e.contains("native, avx2-vnni, avx2, baseline"), "{e}");
    }
}
