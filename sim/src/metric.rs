//! The paper's transfer success rate (its Eq. 6).
//!
//! `s_trans = (1 / M) * sum_i N_suc_i / N_all_i`: for each of the `M` object instances the
//! fraction of its transferred grasps that succeed, averaged over instances (so every object
//! weighs the same however many grasps it got).

use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::trial::TrialOutcome;

/// The trial results of one object instance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ObjectTally {
    /// Successful grasps (`N_suc`).
    pub successes: usize,
    /// All grasps tried (`N_all`).
    pub grasps: usize,
}

impl ObjectTally {
    /// The tally of one object's outcomes.
    pub fn from_outcomes<'a>(outcomes: impl IntoIterator<Item = &'a TrialOutcome>) -> Self {
        let mut tally = Self::default();
        for outcome in outcomes {
            tally.grasps += 1;
            tally.successes += usize::from(outcome.success);
        }
        tally
    }

    /// `successes / grasps`, if the object got any grasp.
    pub fn rate(&self) -> Option<f64> {
        (self.grasps > 0).then(|| self.successes as f64 / self.grasps as f64)
    }
}

/// Eq. 6: the mean over objects of successes / grasps, in [0, 1].
///
/// Errors if there is no object, an object has no grasp (its rate is undefined: the paper's
/// transfer drops grasps, so a caller decides whether an object with none counts as 0), or an
/// object has more successes than grasps.
pub fn transfer_success_rate(objects: &[ObjectTally]) -> Result<f64, SimError> {
    if objects.is_empty() {
        return Err(SimError::InvalidTally("no object to average over".to_string()));
    }
    let mut sum = 0.0;
    for (i, tally) in objects.iter().enumerate() {
        if tally.successes > tally.grasps {
            return Err(SimError::InvalidTally(format!(
                "object {i} has {} successes out of {} grasps",
                tally.successes, tally.grasps
            )));
        }
        sum += tally.rate().ok_or_else(|| {
            SimError::InvalidTally(format!(
                "object {i} has no grasp, its success rate is undefined"
            ))
        })?;
    }
    Ok(sum / objects.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    const RATE_TOLERANCE: f64 = 1e-12;

    #[test]
    fn mean_of_per_object_rates_not_pooled() {
        // 1/2 and 9/10: pooled would be 10/12, Eq. 6 gives (0.5 + 0.9) / 2.
        let rate = transfer_success_rate(&[
            ObjectTally { successes: 1, grasps: 2 },
            ObjectTally { successes: 9, grasps: 10 },
        ])
        .unwrap();
        assert!((rate - 0.7).abs() < RATE_TOLERANCE);
    }

    #[test]
    fn bad_tallies_are_errors() {
        assert!(transfer_success_rate(&[]).is_err());
        assert!(transfer_success_rate(&[ObjectTally { successes: 0, grasps: 0 }]).is_err());
        assert!(transfer_success_rate(&[ObjectTally { successes: 3, grasps: 2 }]).is_err());
    }
}
