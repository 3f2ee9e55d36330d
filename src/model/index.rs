//! Marker indices: 1-based in files, TOML and the UI (as in the lab's notes), 0-based in code.
//!
//! This is the one place where the two are converted. Nothing else adds or subtracts one.

use std::fmt;

/// A 0-based marker index into a recording's or model's marker list.
///
/// Displays as the 1-based number a researcher reads in the lab's notes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct MarkerIndex(pub usize);

impl MarkerIndex {
    /// From the 1-based number used in files and the UI. `None` for 0.
    pub fn from_one_based(number: usize) -> Option<Self> {
        number.checked_sub(1).map(MarkerIndex)
    }

    /// The 1-based number shown to users.
    pub fn one_based(self) -> usize {
        self.0 + 1
    }

    /// The 0-based position in code.
    pub fn zero_based(self) -> usize {
        self.0
    }
}

impl fmt::Display for MarkerIndex {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.one_based())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_based_round_trip() {
        assert_eq!(MarkerIndex::from_one_based(0), None);
        let m = MarkerIndex::from_one_based(22).unwrap();
        assert_eq!(m.zero_based(), 21);
        assert_eq!(m.one_based(), 22);
        assert_eq!(m.to_string(), "22");
    }
}
