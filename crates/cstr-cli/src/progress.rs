//! The progress bar shared by `predict` (many pairs) and `eval`.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar on stderr; indicatif hides it when stderr is not a terminal.
pub fn bar(len: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    let template = format!("{{spinner}} {what} {{bar:30}} {{pos}}/{{len}} [{{elapsed_precise}} < {{eta}}] {{msg}}");
    if let Ok(style) = ProgressStyle::with_template(&template) {
        bar.set_style(style);
    }
    bar
}
