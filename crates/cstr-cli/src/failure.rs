//! How failures reach the user: a single stderr line and an exit code that tells bad input (2)
//! from a bug or an environment problem (1).

use std::fmt;

pub const EXIT_BAD_INPUT: u8 = 2;
pub const EXIT_INTERNAL: u8 = 1;

/// A problem with what the user asked for, found by the CLI itself (bad extension, missing
/// option, unmatched pairs).
#[derive(Debug)]
pub struct BadInput(pub String);

impl fmt::Display for BadInput {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInput {}

/// Returns early with a [`BadInput`].
macro_rules! bad_input {
    ($($arg:tt)*) => {
        return Err(anyhow::Error::new($crate::failure::BadInput(format!($($arg)*))))
    };
}
pub(crate) use bad_input;

/// Everything `cstr-core` reports is about the files it was given (unreadable, undecodable,
/// wrong weights, mismatched sizes): bad input. Anything else is internal.
pub fn exit_code(err: &anyhow::Error) -> u8 {
    let is_bad_input = err
        .chain()
        .any(|cause| cause.is::<BadInput>() || cause.is::<cstr_core::Error>() || cause.is::<std::io::Error>());
    if is_bad_input { EXIT_BAD_INPUT } else { EXIT_INTERNAL }
}

/// How many missing tensor names one error line lists; a foreign checkpoint misses hundreds.
const MISSING_KEYS_SHOWN: usize = 8;

/// The error and its causes on one line. Text shown twice is shown once: a cause its parent
/// already quotes (as `cstr_core::Error::Io` quotes its `io::Error`), or a context that only
/// names a file the cause names too.
pub fn one_line(err: &anyhow::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    for cause in err.chain() {
        let text = match cause.downcast_ref::<cstr_core::Error>() {
            Some(cstr_core::Error::MissingTensors { keys }) if keys.len() > MISSING_KEYS_SHOWN => format!(
                "weights: missing tensors ({} in all, not a CSTR checkpoint?): {}, …",
                keys.len(),
                keys[..MISSING_KEYS_SHOWN].join(", ")
            ),
            _ => cause.to_string(),
        };
        match parts.last_mut() {
            Some(parent) if parent.contains(&text) => {}
            // a context that only names the file, when the cause names it already
            Some(parent) if text.contains(parent.as_str()) => *parent = text,
            _ => parts.push(text),
        }
    }
    parts.join(": ").replace('\n', " ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use anyhow::Context;

    #[test]
    fn repeated_text_is_shown_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file");
        let core = cstr_core::Error::Io { path: "a.png".into(), source: io };
        assert_eq!(one_line(&anyhow::Error::new(core)), "a.png: No such file");
        let named = Err::<(), _>(cstr_core::Error::BadWeights("bad".into())).context("w.safetensors").unwrap_err();
        assert_eq!(one_line(&named), "w.safetensors: weights: bad");
        let inner = cstr_core::Error::NotSafetensors { path: "w.safetensors".into(), reason: "short".into() };
        let doubled = Err::<(), _>(inner).context("w.safetensors").unwrap_err();
        assert_eq!(one_line(&doubled), "w.safetensors: not a safetensors file: short");
    }

    #[test]
    fn bad_input_and_core_errors_exit_2_others_1() {
        assert_eq!(exit_code(&anyhow::Error::new(BadInput("x".into()))), EXIT_BAD_INPUT);
        assert_eq!(exit_code(&anyhow::Error::new(cstr_core::Error::InvalidInput("x".into()))), EXIT_BAD_INPUT);
        assert_eq!(exit_code(&anyhow::anyhow!("internal: something broke")), EXIT_INTERNAL);
    }

    #[test]
    fn long_missing_key_lists_are_cut() {
        let keys = (0..20).map(|i| format!("k{i}")).collect();
        let line = one_line(&anyhow::Error::new(cstr_core::Error::MissingTensors { keys }));
        assert!(line.contains("20 in all") && line.contains("k7") && !line.contains("k8,"), "{line}");
    }
}
