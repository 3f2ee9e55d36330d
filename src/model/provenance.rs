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
//! | 16 + s | filled by method `s` (the marker was missing) |
//! | 32 + s | replaced by method `s` (a measured value was judged wrong and replaced) |
//! | 48 + s | removed by method `s` (judged wrong, left missing) |
//!
//! Method numbers `s` are those of [`FillMethod`]: how a sample came by its value (or lost
//! it). A correction stage of the engine's catalogue may use several methods (the
//! within-block stage fills by rigid fit, pose interpolation or spline), and one method may
//! serve several stages (the spline); each stage declares the methods it writes.

use serde::{Deserialize, Serialize};
use std::fmt;

/// How a sample was filled, replaced or removed, numbered for the provenance codes. (Named
/// "stages" in the legend written into EEGLAB files, which keeps its wording.)
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum FillMethod {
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
    /// A step against the markers around it (an LED jump).
    Spike = 10,
    /// A rigid body's pose from the rest of the person (a PCA over the body plan), then its
    /// template: long occlusions of a whole body.
    Body = 11,
    /// A principal-component model of all the markers, local in time (after Gløersen &
    /// Federolf 2016), chosen over a stage's fill where the expected-error reruns said it
    /// errs less.
    GlobalPca = 12,
    /// A rigid fit of the markers whose distance to the marker stays constant, from both ends
    /// of the gap.
    LocalFit = 13,
}

impl FillMethod {
    pub const ALL: [FillMethod; 13] = [
        FillMethod::RigidWithin,
        FillMethod::RigidBetween,
        FillMethod::RigidAcross,
        FillMethod::Spline,
        FillMethod::PoseInterpolation,
        FillMethod::DistanceOutlier,
        FillMethod::SamePosture,
        FillMethod::Pca,
        FillMethod::Learned,
        FillMethod::Spike,
        FillMethod::Body,
        FillMethod::GlobalPca,
        FillMethod::LocalFit,
    ];

    pub fn from_number(n: u8) -> Option<FillMethod> {
        FillMethod::ALL.into_iter().find(|s| *s as u8 == n)
    }

    pub fn name(self) -> &'static str {
        match self {
            FillMethod::RigidWithin => "rigid within block",
            FillMethod::RigidBetween => "rigid between blocks",
            FillMethod::RigidAcross => "rigid across subjects",
            FillMethod::Spline => "spline",
            FillMethod::PoseInterpolation => "pose interpolation",
            FillMethod::DistanceOutlier => "distance outlier",
            FillMethod::SamePosture => "same posture",
            FillMethod::Pca => "pca",
            FillMethod::Learned => "learned",
            FillMethod::Spike => "spike",
            FillMethod::Body => "body from the others",
            FillMethod::GlobalPca => "pca over all markers",
            FillMethod::LocalFit => "local fit of stable neighbours",
        }
    }
}

/// What happened to a sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ProvenanceKind {
    Missing,
    Measured,
    Filled(FillMethod),
    Replaced(FillMethod),
    Removed(FillMethod),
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

    pub fn filled(method: FillMethod) -> Self {
        Provenance(Self::FILLED_BASE + method as u8)
    }

    pub fn replaced(method: FillMethod) -> Self {
        Provenance(Self::REPLACED_BASE + method as u8)
    }

    pub fn removed(method: FillMethod) -> Self {
        Provenance(Self::REMOVED_BASE + method as u8)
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
            16..=63 => FillMethod::from_number(code % 16).map(|_| p),
            _ => None,
        }
    }

    pub fn kind(self) -> ProvenanceKind {
        let stage = || FillMethod::from_number(self.0 % 16).unwrap_or(FillMethod::RigidWithin);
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

/// The legend of the codes, as written beside them into EEGLAB files
/// (`phaseSpaceCorrectionInfo.provenanceLegend`), made from [`FillMethod::ALL`].
pub fn legend() -> String {
    let methods: Vec<String> = FillMethod::ALL
        .iter()
        .map(|m| format!("{} {}", *m as u8, m.name()))
        .collect();
    format!(
        "0 missing, 1 measured, 16+s filled by stage s, 32+s replaced by stage s, 48+s removed by stage s; stages: {}",
        methods.join(", ")
    )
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
        for stage in FillMethod::ALL {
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
        assert_eq!(Provenance::filled(FillMethod::RigidWithin).code(), 17);
        assert_eq!(Provenance::replaced(FillMethod::RigidWithin).code(), 33);
        assert_eq!(Provenance::filled(FillMethod::Learned).code(), 25);
        assert_eq!(Provenance::removed(FillMethod::DistanceOutlier).code(), 54);
        // Written into every corrected .set: the text users' files carry.
        assert_eq!(
            legend(),
            "0 missing, 1 measured, 16+s filled by stage s, 32+s replaced by stage s, 48+s removed by stage s; stages: 1 rigid within block, 2 rigid between blocks, 3 rigid across subjects, 4 spline, 5 pose interpolation, 6 distance outlier, 7 same posture, 8 pca, 9 learned, 10 spike, 11 body from the others, 12 pca over all markers, 13 local fit of stable neighbours"
        );
        assert_eq!(Provenance::removed(FillMethod::Spike).code(), 58);
        assert_eq!(Provenance::filled(FillMethod::Body).code(), 27);
        assert_eq!(Provenance::filled(FillMethod::GlobalPca).code(), 28);
        assert_eq!(Provenance::filled(FillMethod::LocalFit).code(), 29);
    }
}
