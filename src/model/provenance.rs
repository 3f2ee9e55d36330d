//! Where each sample's value came from.
//!
//! Every sample of every marker carries one [`Provenance`] byte from the moment it is loaded.
//! The byte is stable: it is written into files (as uint8 codes in the EEGLAB info struct),
//! so codes are never renumbered, only added.
//!
//! | code | meaning |
//! |---|---|
//! | 0 | missing (never measured, or removed and not refilled) |
//! | 1 | measured |
//! | 16 + s | filled by stage `s` (the marker was missing) |
//! | 32 + s | replaced by stage `s` (a measured value was judged wrong and replaced) |
//! | 48 + s | removed by stage `s` (judged wrong, left missing) |
//!
//! Stage numbers `s` are those of [`Stage`].

use serde::{Deserialize, Serialize};
use std::fmt;

/// A correction stage, numbered for the provenance codes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum Stage {
    /// Rigid-body fit within a block.
    RigidWithin = 1,
    /// Rigid-body template from the subject's other blocks.
    RigidBetween = 2,
    /// Rigid-body template from other subjects.
    RigidAcross = 3,
    /// Temporal interpolation (spline) of a marker's own trajectory.
    Spline = 4,
    /// Interpolation of a rigid body's pose across a gap.
    PoseInterpolation = 5,
    /// Distance-to-body outlier check of non-rigid markers.
    DistanceOutlier = 6,
    /// Same-posture interpolation of non-rigid markers.
    SamePosture = 7,
    /// Principal-component reconstruction.
    Pca = 8,
    /// Learned (neural network) recovery of a dead marker.
    Learned = 9,
}

impl Stage {
    pub const ALL: [Stage; 9] = [
        Stage::RigidWithin,
        Stage::RigidBetween,
        Stage::RigidAcross,
        Stage::Spline,
        Stage::PoseInterpolation,
        Stage::DistanceOutlier,
        Stage::SamePosture,
        Stage::Pca,
        Stage::Learned,
    ];

    pub fn from_number(n: u8) -> Option<Stage> {
        Stage::ALL.into_iter().find(|s| *s as u8 == n)
    }

    pub fn name(self) -> &'static str {
        match self {
            Stage::RigidWithin => "rigid within block",
            Stage::RigidBetween => "rigid between blocks",
            Stage::RigidAcross => "rigid across subjects",
            Stage::Spline => "spline",
            Stage::PoseInterpolation => "pose interpolation",
            Stage::DistanceOutlier => "distance outlier",
            Stage::SamePosture => "same posture",
            Stage::Pca => "pca",
            Stage::Learned => "learned",
        }
    }
}

/// What happened to a sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ProvenanceKind {
    Missing,
    Measured,
    Filled(Stage),
    Replaced(Stage),
    Removed(Stage),
}

/// One sample's provenance, stored as its stable one-byte code.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
#[repr(transparent)]
pub struct Provenance(u8);

impl Provenance {
    pub const MISSING: Provenance = Provenance(0);
    pub const MEASURED: Provenance = Provenance(1);

    const FILLED_BASE: u8 = 16;
    const REPLACED_BASE: u8 = 32;
    const REMOVED_BASE: u8 = 48;

    pub fn filled(stage: Stage) -> Self {
        Provenance(Self::FILLED_BASE + stage as u8)
    }

    pub fn replaced(stage: Stage) -> Self {
        Provenance(Self::REPLACED_BASE + stage as u8)
    }

    pub fn removed(stage: Stage) -> Self {
        Provenance(Self::REMOVED_BASE + stage as u8)
    }

    /// The code written to files.
    pub fn code(self) -> u8 {
        self.0
    }

    /// Reads a code back; `None` for a code no version of mocapfix writes.
    pub fn from_code(code: u8) -> Option<Self> {
        let p = Provenance(code);
        match code {
            0 | 1 => Some(p),
            16..=63 => Stage::from_number(code % 16).map(|_| p),
            _ => None,
        }
    }

    pub fn kind(self) -> ProvenanceKind {
        let stage = || Stage::from_number(self.0 % 16).unwrap_or(Stage::RigidWithin);
        match self.0 {
            0 => ProvenanceKind::Missing,
            1 => ProvenanceKind::Measured,
            16..=31 => ProvenanceKind::Filled(stage()),
            32..=47 => ProvenanceKind::Replaced(stage()),
            48..=63 => ProvenanceKind::Removed(stage()),
            _ => ProvenanceKind::Missing,
        }
    }

    /// The sample holds a usable position (measured, filled or replaced).
    pub fn has_value(self) -> bool {
        !matches!(
            self.kind(),
            ProvenanceKind::Missing | ProvenanceKind::Removed(_)
        )
    }

    pub fn is_measured(self) -> bool {
        self == Self::MEASURED
    }
}

impl Default for Provenance {
    fn default() -> Self {
        Self::MISSING
    }
}

impl fmt::Debug for Provenance {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self)
    }
}

impl fmt::Display for Provenance {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.kind() {
            ProvenanceKind::Missing => f.write_str("missing"),
            ProvenanceKind::Measured => f.write_str("measured"),
            ProvenanceKind::Filled(s) => write!(f, "filled by {}", s.name()),
            ProvenanceKind::Replaced(s) => write!(f, "replaced by {}", s.name()),
            ProvenanceKind::Removed(s) => write!(f, "removed by {}", s.name()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_for_every_stage() {
        for stage in Stage::ALL {
            for p in [
                Provenance::filled(stage),
                Provenance::replaced(stage),
                Provenance::removed(stage),
            ] {
                assert_eq!(Provenance::from_code(p.code()), Some(p));
            }
            assert_eq!(
                Provenance::filled(stage).kind(),
                ProvenanceKind::Filled(stage)
            );
            assert!(Provenance::replaced(stage).has_value());
            assert!(!Provenance::removed(stage).has_value());
        }
        assert_eq!(Provenance::from_code(2), None);
        assert_eq!(Provenance::from_code(16), None);
        assert_eq!(Provenance::from_code(200), None);
        assert!(!Provenance::MISSING.has_value());
        assert!(Provenance::MEASURED.has_value());
    }

    #[test]
    fn codes_are_stable() {
        // These numbers are written into users' files: they must never change.
        assert_eq!(Provenance::filled(Stage::RigidWithin).code(), 17);
        assert_eq!(Provenance::replaced(Stage::RigidWithin).code(), 33);
        assert_eq!(Provenance::filled(Stage::Learned).code(), 25);
        assert_eq!(Provenance::removed(Stage::DistanceOutlier).code(), 54);
    }
}
