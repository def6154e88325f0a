//! An opt-in stage profile of the native forward pass ([`super::Cstr::forward_profiled`]).
//!
//! The stages are those of the official network, in the order they run. When no profile is
//! asked for, the forward pass reads no clock: [`StageClock::off`] is a `None` that every lap
//! checks and skips.

use std::time::{Duration, Instant};

/// A stage of the forward pass, as the roofline benchmark reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Stage {
    /// The SPP backbone of both images.
    Backbone,
    /// The dense-block tokenizer of both images, the context pooling and the channels-last
    /// layout the transformer reads.
    Tokenizer,
    /// The relative sine tables (their projections run inside each attention call).
    PositionEncodings,
    /// Transformer layer `i`: its self- and cross-attentions on both paths (the last layer:
    /// what its left-update logits need), not its fusion.
    Attention(usize),
    /// The path-fusion convolutions (`merge.0`, `merge.1`) of every layer but the last.
    PathFusion,
    /// Optimal transport (Sinkhorn) and the raw regression, per row; the rows run inside the
    /// last layer's parallel loop, so its wall time is estimated (see
    /// [`super::Cstr::forward_profiled`]).
    Regression,
    /// `masknet` and the convex ×4 upsampling, then the nearest resize to the input size.
    Upsampling,
    /// The full-resolution context adjustment layer.
    ContextAdjustment,
}

impl Stage {
    /// Every stage of a forward pass with `layers` transformer layers, in running order.
    pub fn all(layers: usize) -> Vec<Stage> {
        let mut stages = vec![Stage::Backbone, Stage::Tokenizer, Stage::PositionEncodings];
        stages.extend((0..layers).map(Stage::Attention));
        stages.extend([Stage::PathFusion, Stage::Regression, Stage::Upsampling, Stage::ContextAdjustment]);
        stages
    }

    pub fn name(self) -> String {
        match self {
            Stage::Backbone => "backbone".into(),
            Stage::Tokenizer => "tokenizer".into(),
            Stage::PositionEncodings => "position encodings".into(),
            Stage::Attention(i) => format!("attention layer {i}"),
            Stage::PathFusion => "path fusion".into(),
            Stage::Regression => "regression + Sinkhorn".into(),
            Stage::Upsampling => "upsampling".into(),
            Stage::ContextAdjustment => "context adjustment".into(),
        }
    }
}

/// Wall time per stage of one forward pass (a stage that runs in several pieces, such as the
/// fusion of every layer, is their sum).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Profile {
    times: Vec<(Stage, Duration)>,
}

impl Profile {
    fn add(&mut self, stage: Stage, time: Duration) {
        match self.times.iter_mut().find(|(s, _)| *s == stage) {
            Some((_, t)) => *t += time,
            None => self.times.push((stage, time)),
        }
    }

    /// The time of `stage` (zero if it did not run).
    pub fn time(&self, stage: Stage) -> Duration {
        self.times.iter().find(|(s, _)| *s == stage).map_or(Duration::ZERO, |(_, t)| *t)
    }

    /// The stages that ran, in running order, with their times.
    pub fn stages(&self) -> &[(Stage, Duration)] {
        &self.times
    }

    pub fn total(&self) -> Duration {
        self.times.iter().map(|(_, t)| *t).sum()
    }
}

/// Charges the wall time between laps to stages of a [`Profile`], or does nothing.
pub(crate) struct StageClock<'a> {
    on: Option<(&'a mut Profile, Instant)>,
    /// Each lap's stage and instant, for a task trace to be cut into stages.
    laps: Option<&'a mut Vec<(Stage, Instant)>>,
}

impl<'a> StageClock<'a> {
    pub(crate) fn off() -> Self {
        Self { on: None, laps: None }
    }

    pub(crate) fn on(profile: &'a mut Profile) -> Self {
        Self { on: Some((profile, Instant::now())), laps: None }
    }

    /// [`Self::on`], also keeping every lap's stage and instant in `laps`.
    pub(crate) fn with_laps(profile: &'a mut Profile, laps: &'a mut Vec<(Stage, Instant)>) -> Self {
        Self { on: Some((profile, Instant::now())), laps: Some(laps) }
    }

    pub(crate) fn is_on(&self) -> bool {
        self.on.is_some()
    }

    /// Charges the time since the previous lap (or the start) to `stage`.
    pub(crate) fn lap(&mut self, stage: Stage) {
        if let Some((profile, since)) = &mut self.on {
            let now = Instant::now();
            profile.add(stage, now - *since);
            *since = now;
            if let Some(laps) = &mut self.laps {
                laps.push((stage, now));
            }
        }
    }

    /// Moves `time` (at most what `from` has) from stage `from` to stage `to`.
    pub(crate) fn reassign(&mut self, from: Stage, to: Stage, time: Duration) {
        if let Some((profile, _)) = &mut self.on {
            let moved = time.min(profile.time(from));
            if let Some((_, t)) = profile.times.iter_mut().find(|(s, _)| *s == from) {
                *t -= moved;
            }
            profile.add(to, moved);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn laps_charge_their_stage_and_reassign_moves_time() {
        let mut profile = Profile::default();
        let mut clock = StageClock::on(&mut profile);
        std::thread::sleep(Duration::from_millis(5));
        clock.lap(Stage::Backbone);
        clock.lap(Stage::PathFusion);
        clock.lap(Stage::PathFusion);
        clock.reassign(Stage::Backbone, Stage::Regression, Duration::from_millis(2));
        clock.reassign(Stage::PathFusion, Stage::Regression, Duration::from_secs(1));
        let stages: Vec<Stage> = profile.stages().iter().map(|(s, _)| *s).collect();
        assert_eq!(stages, [Stage::Backbone, Stage::PathFusion, Stage::Regression]);
        assert!(profile.time(Stage::Backbone) >= Duration::from_millis(3));
        assert_eq!(profile.time(Stage::PathFusion), Duration::ZERO, "capped at what the stage had");
        assert!(profile.time(Stage::Regression) >= Duration::from_millis(2));
        assert_eq!(profile.time(Stage::Upsampling), Duration::ZERO);

        let mut untouched = Profile::default();
        let mut off = StageClock::off();
        off.lap(Stage::Backbone);
        assert!(!off.is_on());
        assert_eq!(untouched.total(), Duration::ZERO);
        untouched.add(Stage::Upsampling, Duration::from_millis(1));
        assert_eq!(untouched.total(), Duration::from_millis(1));
    }
}
