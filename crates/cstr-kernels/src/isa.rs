//! The one instruction-set switch: the level this CPU runs, detected once.
//!
//! Levels, lowest first: `portable` (no SIMD beyond the target's baseline; the only level on
//! architectures other than x86-64), `avx2` (AVX2 + FMA), `avx512` (AVX-512 F, VL, DQ, BW),
//! `amx` (AVX-512 plus AMX-TILE, AMX-BF16 and AVX512-BF16, with the tile state granted by
//! Linux). An [`Isa`] value exists only for a level this CPU has: every kernel takes one and
//! may use any instruction its level implies. `CSTR_ISA=<level>` caps the level in use, the
//! way oneDNN's `ONEDNN_MAX_CPU_ISA` does.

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
}

impl Level {
    pub const ALL: [Level; 4] = [Level::Portable, Level::Avx2, Level::Avx512, Level::Amx];

    pub fn name(self) -> &'static str {
        match self {
            Level::Portable => "portable",
            Level::Avx2 => "avx2",
            Level::Avx512 => "avx512",
            Level::Amx => "amx",
        }
    }

    /// The CPU (or OS) features this level needs that this machine lacks, empty where it runs.
    pub fn missing_features(self) -> Vec<&'static str> {
        let mut missing = Vec::new();
        if self >= Level::Avx2 {
            missing.extend(detect::missing_avx2());
        }
        if self >= Level::Avx512 {
            missing.extend(detect::missing_avx512());
        }
        if self >= Level::Amx {
            missing.extend(detect::missing_amx());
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
            let highest = Level::ALL.into_iter().rev().find(|l| l.missing_features().is_empty());
            Isa(highest.unwrap_or(Level::Portable))
        })
    }

    /// The level in use by default: [`Isa::detected`] capped by `CSTR_ISA` where it is set
    /// (a cap above the detected level leaves the detected one).
    pub fn from_env() -> Result<Self, IsaError> {
        match std::env::var(ENV_VAR) {
            Ok(value) if !value.trim().is_empty() => {
                let cap = value.parse::<Level>().map_err(|_| IsaError::BadEnv(value))?;
                Ok(Isa::detected().capped(cap))
            }
            _ => Ok(Isa::detected()),
        }
    }

    /// This level or `cap`, whichever is lower.
    pub fn capped(self, cap: Level) -> Self {
        Isa(self.0.min(cap))
    }

    /// Every level this machine has up to the level in use ([`Isa::from_env`], or the
    /// detected one where `CSTR_ISA` is not a level), lowest first: what the tests run.
    pub fn available() -> Vec<Isa> {
        let top = Isa::from_env().unwrap_or_else(|_| Isa::detected());
        Level::ALL.into_iter().filter(|&l| l <= top.0).map(Isa).collect()
    }

    pub fn level(self) -> Level {
        self.0
    }

    pub fn name(self) -> &'static str {
        self.0.name()
    }

    /// Whether kernels of `level` may run under this one.
    pub fn has(self, level: Level) -> bool {
        self.0 >= level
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

    pub fn missing_amx() -> Vec<&'static str> {
        #[cfg(amx)]
        {
            let mut missing = missing(&[("avx512bf16", has!("avx512bf16"))]);
            let cpu = crate::x86_64::amx::cpu_features();
            missing.extend(cpu);
            if missing.is_empty() && !crate::x86_64::amx::tile_state_granted() {
                missing.push("the AMX tile state from the OS (arch_prctl)");
            }
            missing
        }
        #[cfg(not(amx))]
        vec!["Linux (the AMX tile state is asked for with arch_prctl)"]
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod detect {
    pub fn missing_avx2() -> Vec<&'static str> {
        vec!["an x86-64 CPU"]
    }

    pub fn missing_avx512() -> Vec<&'static str> {
        Vec::new()
    }

    pub fn missing_amx() -> Vec<&'static str> {
        Vec::new()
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
        assert!(err.contains("avx-512") && err.contains("portable, avx2, avx512, amx"), "{err}");
    }

    #[test]
    fn available_levels_are_constructible_and_the_others_name_what_is_missing() {
        let available = Isa::available();
        assert_eq!(available[0], Isa::portable());
        assert!(available.windows(2).all(|w| w[0] < w[1]));
        for level in Level::ALL {
            match Isa::new(level) {
                Ok(isa) => assert!(isa <= Isa::detected() && isa.level() == level),
                Err(IsaError::Missing { level: l, features }) => {
                    assert!(l == level && level > Isa::detected().level() && !features.is_empty());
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
        assert_eq!(top.capped(Level::Portable), Isa::portable());
        assert_eq!(top.capped(Level::Amx), top);
        assert!(top.has(Level::Portable) && !Isa::portable().has(Level::Avx2));
    }
}
