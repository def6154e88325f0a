//! The one instruction-set switch: the level this CPU runs, detected once.
//!
//! Each architecture has its own ladder of levels, lowest first, and `portable` (no SIMD beyond
//! the target's baseline) is the bottom rung of every ladder:
//! - x86-64: `portable` < `avx2` (AVX2 + FMA) < `avx512` (AVX-512 F, VL, DQ, BW) < `amx`
//!   (AVX-512 plus AMX-TILE, AMX-BF16 and AVX512-BF16, with the tile state granted by Linux);
//! - aarch64: `portable` < `neon` (Advanced SIMD with the project's hand-written kernels; NEON is
//!   part of the aarch64 baseline, so `portable` code is auto-vectorised with it too).
//!
//! An [`Isa`] value exists only for a level this CPU has: every kernel takes one and may use any
//! instruction its level implies. `CSTR_ISA=<level>` caps the level in use, the way oneDNN's
//! `ONEDNN_MAX_CPU_ISA` does; a level of another architecture is an error naming what it needs.
//!
//! # The bf16 dot product: a capability of a level, not a level
//! Three instruction sets multiply pairs of bf16 values and sum them in f32: AVX512-BF16
//! (`vdpbf16ps`, AMD Zen 4/5, Intel Cooper Lake and later), AMX-BF16 tiles (`tdpbf16ps`, Intel
//! Sapphire Rapids and later) and Arm FEAT_BF16 (`bfdot`/`bfmmla`, Armv8.6: Graviton 3/4,
//! Neoverse V1/V2/N2, Apple M2 and later). None of them changes what the f32 kernels of a level
//! may use, so they are not rungs of the ladder: [`Isa::bf16_dot`] says which one (if any) the
//! level in use has, and the bf16 precision runs wherever it is `Some`. `amx` always has
//! [`Bf16Dot::Amx`]; `avx512` has [`Bf16Dot::Avx512Bf16`] where the CPU has AVX512-BF16 (so
//! `CSTR_ISA=avx512` on an AMX machine runs the AVX512-BF16 kernels); `neon` has
//! [`Bf16Dot::NeonBf16`] where the CPU has FEAT_BF16; `portable`, `avx2` and plain NEON have none.
//!
//! Detection lives here alone (CPUID, `arch_prctl`, `is_aarch64_feature_detected!`): the kernel
//! modules ask an [`Isa`], never the CPU, so that imports run one way (kernels → `isa`).

use std::fmt;
use std::str::FromStr;
use std::sync::OnceLock;

/// The environment variable that caps the level in use.
pub const ENV_VAR: &str = "CSTR_ISA";

/// An instruction-set level, lowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Level {
    Portable,
    Avx2,
    Avx512,
    Amx,
    Neon,
}

/// The architecture a level belongs to (`portable` belongs to every one).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Arch {
    Any,
    X86_64,
    Aarch64,
}

impl Arch {
    /// The architecture this build targets.
    pub const fn current() -> Arch {
        if cfg!(target_arch = "x86_64") {
            Arch::X86_64
        } else if cfg!(target_arch = "aarch64") {
            Arch::Aarch64
        } else {
            Arch::Any
        }
    }
}

impl Level {
    /// Every level of every architecture, each ladder lowest first.
    pub const ALL: [Level; 5] = [Level::Portable, Level::Avx2, Level::Avx512, Level::Amx, Level::Neon];

    pub fn name(self) -> &'static str {
        match self {
            Level::Portable => "portable",
            Level::Avx2 => "avx2",
            Level::Avx512 => "avx512",
            Level::Amx => "amx",
            Level::Neon => "neon",
        }
    }

    pub const fn arch(self) -> Arch {
        match self {
            Level::Portable => Arch::Any,
            Level::Avx2 | Level::Avx512 | Level::Amx => Arch::X86_64,
            Level::Neon => Arch::Aarch64,
        }
    }

    /// Whether this level belongs to the architecture this build targets.
    pub fn is_native(self) -> bool {
        matches!(self.arch(), Arch::Any) || self.arch() == Arch::current()
    }

    /// Whether code of `lower` may run where this level runs: the same ladder, not above.
    pub fn includes(self, lower: Level) -> bool {
        lower == Level::Portable || (lower.arch() == self.arch() && lower <= self)
    }

    /// The levels of this build's architecture, lowest first.
    pub fn ladder() -> impl Iterator<Item = Level> {
        Level::ALL.into_iter().filter(|l| l.is_native())
    }

    /// The CPU (or OS) features this level needs that this machine lacks, empty where it runs.
    pub fn missing_features(self) -> Vec<&'static str> {
        let mut missing = Vec::new();
        if self.includes(Level::Avx2) {
            missing.extend(detect::missing_avx2());
        }
        if self.includes(Level::Avx512) {
            missing.extend(detect::missing_avx512());
        }
        if self.includes(Level::Amx) {
            missing.extend(detect::missing_amx());
        }
        if self.includes(Level::Neon) {
            missing.extend(detect::missing_neon());
        }
        missing
    }
}

impl fmt::Display for Level {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Level {
    type Err = IsaError;

    fn from_str(s: &str) -> Result<Self, IsaError> {
        let wanted = s.trim().to_ascii_lowercase();
        Level::ALL.into_iter().find(|l| l.name() == wanted).ok_or_else(|| IsaError::UnknownLevel(s.to_string()))
    }
}

/// Why a level cannot be used.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum IsaError {
    /// Not the name of a level.
    UnknownLevel(String),
    /// The CPU (or OS) lacks the features the level needs.
    Missing { level: Level, features: Vec<&'static str> },
    /// `CSTR_ISA` holds something that is not a level.
    BadEnv(String),
}

fn valid_names() -> String {
    Level::ALL.map(Level::name).join(", ")
}

impl fmt::Display for IsaError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            IsaError::UnknownLevel(s) => write!(f, "unknown instruction-set level `{s}` (valid: {})", valid_names()),
            IsaError::Missing { level, features } => {
                write!(f, "instruction-set level {level} needs {}, which this machine lacks", features.join(", "))
            }
            IsaError::BadEnv(s) => {
                write!(f, "{ENV_VAR}=`{s}` is not an instruction-set level (valid: {})", valid_names())
            }
        }
    }
}

impl std::error::Error for IsaError {}

/// A bf16 dot-product instruction set: products of pairs of bf16 values summed in f32.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Bf16Dot {
    /// AVX512-BF16's `vdpbf16ps` at the `avx512` level (16 lanes, one pair each).
    Avx512Bf16,
    /// AMX-BF16 tiles (`tdpbf16ps`) at the `amx` level.
    Amx,
    /// Arm FEAT_BF16 (`bfdot`, `bfmmla`) at the `neon` level.
    NeonBf16,
}

impl Bf16Dot {
    pub fn name(self) -> &'static str {
        match self {
            Bf16Dot::Avx512Bf16 => "avx512-bf16",
            Bf16Dot::Amx => "amx-bf16",
            Bf16Dot::NeonBf16 => "neon-bf16",
        }
    }
}

impl fmt::Display for Bf16Dot {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What a CPU needs for the bf16 precision, for the errors of the levels without one.
pub const BF16_DOT_NEEDS: &str = "a CPU with a bf16 dot product: AVX512-BF16 (AMD Zen 4/5, Intel Cooper Lake and \
                                  later), AMX-BF16, or Arm FEAT_BF16";

/// A level this CPU has: the witness every kernel takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Isa(Level);

impl Isa {
    /// `level`, where this machine has it.
    pub fn new(level: Level) -> Result<Self, IsaError> {
        let features = level.missing_features();
        match features.is_empty() {
            true => Ok(Isa(level)),
            false => Err(IsaError::Missing { level, features }),
        }
    }

    /// The lowest level, which every machine has.
    pub const fn portable() -> Self {
        Isa(Level::Portable)
    }

    /// The highest level this machine has, ignoring `CSTR_ISA` (asked once).
    pub fn detected() -> Self {
        static DETECTED: OnceLock<Isa> = OnceLock::new();
        *DETECTED.get_or_init(|| {
            let highest = Level::ladder().filter(|l| l.missing_features().is_empty()).last();
            Isa(highest.unwrap_or(Level::Portable))
        })
    }

    /// The level in use by default: [`Isa::detected`] capped by `CSTR_ISA` where it is set
    /// (a cap above the detected level leaves the detected one; a level of another
    /// architecture is an error naming what it needs).
    pub fn from_env() -> Result<Self, IsaError> {
        match std::env::var(ENV_VAR) {
            Ok(value) if !value.trim().is_empty() => {
                let cap = value.parse::<Level>().map_err(|_| IsaError::BadEnv(value))?;
                Isa::detected().capped(cap)
            }
            _ => Ok(Isa::detected()),
        }
    }

    /// This level or `cap`, whichever is lower on this architecture's ladder; `cap` of another
    /// architecture is [`IsaError::Missing`].
    pub fn capped(self, cap: Level) -> Result<Self, IsaError> {
        if !cap.is_native() {
            return Err(IsaError::Missing { level: cap, features: cap.missing_features() });
        }
        Ok(Isa(self.0.min(cap)))
    }

    /// Every level this machine has up to the level in use ([`Isa::from_env`], or the
    /// detected one where `CSTR_ISA` is not a level of this machine), lowest first: what the
    /// tests run.
    pub fn available() -> Vec<Isa> {
        let top = Isa::from_env().unwrap_or_else(|_| Isa::detected());
        Level::ALL.into_iter().filter(|&l| top.has(l)).map(Isa).collect()
    }

    pub fn level(self) -> Level {
        self.0
    }

    pub fn name(self) -> &'static str {
        self.0.name()
    }

    /// Whether kernels of `level` may run under this one (the same ladder, not above).
    pub fn has(self, level: Level) -> bool {
        self.0.includes(level)
    }

    /// The bf16 dot product kernels at this level may use (see the module header), `None` at
    /// `portable`, `avx2` and on a NEON CPU without FEAT_BF16.
    pub fn bf16_dot(self) -> Option<Bf16Dot> {
        match self.0 {
            Level::Amx => Some(Bf16Dot::Amx),
            Level::Avx512 if detect::has_avx512_bf16() => Some(Bf16Dot::Avx512Bf16),
            Level::Neon if detect::has_neon_bf16() => Some(Bf16Dot::NeonBf16),
            _ => None,
        }
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(target_arch = "x86_64")]
mod detect {
    use std::arch::is_x86_feature_detected as has;

    fn missing(features: &[(&'static str, bool)]) -> Vec<&'static str> {
        features.iter().filter(|(_, present)| !present).map(|(name, _)| *name).collect()
    }

    pub fn missing_avx2() -> Vec<&'static str> {
        missing(&[("avx2", has!("avx2")), ("fma", has!("fma"))])
    }

    pub fn missing_avx512() -> Vec<&'static str> {
        missing(&[
            ("avx512f", has!("avx512f")),
            ("avx512vl", has!("avx512vl")),
            ("avx512dq", has!("avx512dq")),
            ("avx512bw", has!("avx512bw")),
        ])
    }

    pub fn has_avx512_bf16() -> bool {
        has!("avx512bf16")
    }

    pub fn has_neon_bf16() -> bool {
        false
    }

    pub fn missing_amx() -> Vec<&'static str> {
        #[cfg(amx)]
        {
            let mut missing = missing(&[("avx512bf16", has!("avx512bf16"))]);
            missing.extend(missing_amx_cpuid());
            if missing.is_empty() && !tile_state_granted() {
                missing.push("the AMX tile state from the OS (arch_prctl)");
            }
            missing
        }
        #[cfg(not(amx))]
        vec!["Linux (the AMX tile state is asked for with arch_prctl)"]
    }

    pub fn missing_neon() -> Vec<&'static str> {
        vec!["an aarch64 CPU with NEON"]
    }

    /// The AMX features CPUID does not report (leaf 7, EDX bit 22 AMX-BF16, bit 24 AMX-TILE;
    /// leaf 7 exists when the max leaf is at least 7). `std` has no names for them yet.
    #[cfg(amx)]
    fn missing_amx_cpuid() -> Vec<&'static str> {
        use std::arch::x86_64::{__cpuid, __cpuid_count};
        let edx = if __cpuid(0).eax < 7 { 0 } else { __cpuid_count(7, 0).edx };
        [(22, "amx-bf16"), (24, "amx-tile")]
            .into_iter()
            .filter(|&(bit, _)| edx & (1 << bit) == 0)
            .map(|(_, name)| name)
            .collect()
    }

    /// Whether Linux granted this process the AMX tile state (asked once).
    #[cfg(amx)]
    fn tile_state_granted() -> bool {
        static GRANTED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *GRANTED.get_or_init(request_tile_permission)
    }

    /// Asks Linux for the AMX tile-data state (`ARCH_REQ_XCOMP_PERM`, `XFEATURE_XTILEDATA`).
    #[cfg(amx)]
    fn request_tile_permission() -> bool {
        const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
        const XFEATURE_XTILEDATA: libc::c_long = 18;
        // SAFETY: arch_prctl with these arguments only changes this process's XSAVE permissions.
        unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod detect {
    // One "x86-64 CPU" for the whole x86 ladder (asked at its first rung).
    pub fn missing_avx2() -> Vec<&'static str> {
        vec!["an x86-64 CPU"]
    }

    pub fn missing_avx512() -> Vec<&'static str> {
        Vec::new()
    }

    pub fn missing_amx() -> Vec<&'static str> {
        Vec::new()
    }

    pub fn has_avx512_bf16() -> bool {
        false
    }

    #[cfg(target_arch = "aarch64")]
    pub fn has_neon_bf16() -> bool {
        std::arch::is_aarch64_feature_detected!("bf16")
    }

    #[cfg(not(target_arch = "aarch64"))]
    pub fn has_neon_bf16() -> bool {
        false
    }

    #[cfg(target_arch = "aarch64")]
    pub fn missing_neon() -> Vec<&'static str> {
        match std::arch::is_aarch64_feature_detected!("neon") {
            true => Vec::new(),
            false => vec!["neon"],
        }
    }

    #[cfg(not(target_arch = "aarch64"))]
    pub fn missing_neon() -> Vec<&'static str> {
        vec!["an aarch64 CPU with NEON"]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_misspellings_list_the_levels() {
        for level in Level::ALL {
            assert_eq!(level.name().parse::<Level>(), Ok(level));
            assert_eq!(level.name().to_uppercase().parse::<Level>(), Ok(level));
        }
        let err = "avx-512".parse::<Level>().unwrap_err().to_string();
        assert!(err.contains("avx-512") && err.contains("portable, avx2, avx512, amx, neon"), "{err}");
    }

    #[test]
    fn available_levels_are_constructible_and_the_others_name_what_is_missing() {
        let available = Isa::available();
        assert_eq!(available[0], Isa::portable());
        assert!(available.windows(2).all(|w| w[0] < w[1]));
        for level in Level::ALL {
            match Isa::new(level) {
                // Ladder-aware: on aarch64 `neon` is detected and the x86 levels (below it in
                // the enum's order) are missing.
                Ok(isa) => assert!(Isa::detected().has(level) && isa.level() == level),
                Err(IsaError::Missing { level: l, features }) => {
                    assert!(l == level && !Isa::detected().has(level) && !features.is_empty());
                    let message = IsaError::Missing { level: l, features: features.clone() }.to_string();
                    assert!(message.contains(features[0]), "{message}");
                }
                Err(other) => panic!("{other}"),
            }
        }
    }

    #[test]
    fn a_cap_lowers_but_never_raises() {
        let top = Isa::detected();
        let highest = Level::ladder().last().unwrap();
        assert_eq!(top.capped(Level::Portable), Ok(Isa::portable()));
        assert_eq!(top.capped(highest), Ok(top));
        assert!(top.has(Level::Portable) && !Isa::portable().has(Level::Avx2) && !Isa::portable().has(Level::Neon));
    }

    #[test]
    fn the_bf16_dot_product_follows_the_level_and_the_cpu() {
        for isa in Isa::available() {
            let dot = isa.bf16_dot();
            match isa.level() {
                Level::Portable | Level::Avx2 => assert_eq!(dot, None, "{isa}"),
                Level::Amx => assert_eq!(dot, Some(Bf16Dot::Amx)),
                Level::Avx512 => assert_eq!(dot.is_some(), detect::has_avx512_bf16(), "{isa}: {dot:?}"),
                Level::Neon => assert_eq!(dot.is_some(), detect::has_neon_bf16(), "{isa}: {dot:?}"),
            }
            assert!(dot.is_none_or(|d| matches!(
                (d, isa.level()),
                (Bf16Dot::Avx512Bf16, Level::Avx512) | (Bf16Dot::Amx, Level::Amx) | (Bf16Dot::NeonBf16, Level::Neon)
            )));
        }
        // Capping an AMX (or AVX512-BF16) machine at avx512 keeps its AVX512-BF16 products.
        #[cfg(target_arch = "x86_64")]
        if let Some(avx512) = Isa::detected().capped(Level::Avx512).ok().filter(|isa| isa.level() == Level::Avx512) {
            let want = std::arch::is_x86_feature_detected!("avx512bf16").then_some(Bf16Dot::Avx512Bf16);
            assert_eq!(avx512.bf16_dot(), want);
        }
        #[cfg(target_arch = "aarch64")]
        if let Ok(neon) = Isa::new(Level::Neon) {
            let want = std::arch::is_aarch64_feature_detected!("bf16").then_some(Bf16Dot::NeonBf16);
            assert_eq!(neon.bf16_dot(), want);
        }
        assert_eq!(Isa::portable().bf16_dot(), None);
        assert!(BF16_DOT_NEEDS.contains("AVX512-BF16") && BF16_DOT_NEEDS.contains("FEAT_BF16"));
    }

    #[test]
    fn ladders_do_not_mix_and_a_foreign_level_names_its_architecture() {
        // An x86 level never includes neon, whatever the enum's order, and the other way round.
        for x86 in [Level::Avx2, Level::Avx512, Level::Amx] {
            assert!(!x86.includes(Level::Neon) && !Level::Neon.includes(x86));
            assert!(x86.includes(Level::Portable));
        }
        assert!(Level::Neon.includes(Level::Portable) && Level::Amx.includes(Level::Avx2));
        let foreign = Level::ALL.into_iter().filter(|l| !l.is_native());
        for level in foreign {
            let err = Isa::detected().capped(level).unwrap_err();
            let message = err.to_string();
            let wanted = match level.arch() {
                Arch::Aarch64 => "aarch64",
                _ => "x86-64",
            };
            assert!(message.contains(level.name()) && message.contains(wanted), "{message}");
            assert!(Isa::new(level).is_err());
        }
        let ladder: Vec<Level> = Level::ladder().collect();
        match Arch::current() {
            Arch::X86_64 => assert_eq!(ladder, [Level::Portable, Level::Avx2, Level::Avx512, Level::Amx]),
            Arch::Aarch64 => assert_eq!(ladder, [Level::Portable, Level::Neon]),
            Arch::Any => assert_eq!(ladder, [Level::Portable]),
        }
    }
}
