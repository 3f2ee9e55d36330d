//! Length units of source files. Inside mocapfix every position is in millimetres.

use serde::{Deserialize, Serialize};
use std::fmt;

/// The length unit a source file stored its coordinates in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LengthUnit {
    #[serde(rename = "m")]
    Metres,
    #[serde(rename = "cm")]
    Centimetres,
    #[serde(rename = "mm")]
    Millimetres,
}

impl LengthUnit {
    /// Multiply a value in this unit by this to get millimetres.
    pub fn mm_per_unit(self) -> f64 {
        match self {
            LengthUnit::Metres => 1000.0,
            LengthUnit::Centimetres => 10.0,
            LengthUnit::Millimetres => 1.0,
        }
    }

    /// Parses the unit strings found in C3D `POINT:UNITS`, TRC headers and CSV comments.
    pub fn parse(text: &str) -> Option<Self> {
        match text.trim().trim_matches('\0').to_ascii_lowercase().as_str() {
            "m" | "meter" | "meters" | "metre" | "metres" => Some(LengthUnit::Metres),
            "cm" | "centimeter" | "centimeters" | "centimetre" | "centimetres" => {
                Some(LengthUnit::Centimetres)
            }
            "mm" | "millimeter" | "millimeters" | "millimetre" | "millimetres" => {
                Some(LengthUnit::Millimetres)
            }
            _ => None,
        }
    }

    pub fn symbol(self) -> &'static str {
        match self {
            LengthUnit::Metres => "m",
            LengthUnit::Centimetres => "cm",
            LengthUnit::Millimetres => "mm",
        }
    }

    /// Guesses metres or millimetres from the median per-frame extent of a marker cloud,
    /// given in the file's own (unknown) unit.
    ///
    /// A person wearing markers spans 0.2-2.5 m in any one frame: that is 0.2-2.5 in metres
    /// and 200-2500 in millimetres. Extents below 20 are taken as metres, above as
    /// millimetres. Centimetres are never guessed: they must be declared.
    pub fn guess_from_extent(median_extent: f64) -> Option<Self> {
        if !median_extent.is_finite() || median_extent <= 0.0 {
            None
        } else if median_extent < 20.0 {
            Some(LengthUnit::Metres)
        } else {
            Some(LengthUnit::Millimetres)
        }
    }
}

impl fmt::Display for LengthUnit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.symbol())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_and_scale() {
        assert_eq!(LengthUnit::parse("mm\0\0"), Some(LengthUnit::Millimetres));
        assert_eq!(LengthUnit::parse(" M "), Some(LengthUnit::Metres));
        assert_eq!(LengthUnit::parse("inch"), None);
        assert_eq!(LengthUnit::Metres.mm_per_unit(), 1000.0);
    }

    #[test]
    fn guess() {
        assert_eq!(LengthUnit::guess_from_extent(1.7), Some(LengthUnit::Metres));
        assert_eq!(
            LengthUnit::guess_from_extent(1700.0),
            Some(LengthUnit::Millimetres)
        );
        assert_eq!(LengthUnit::guess_from_extent(f64::NAN), None);
    }
}
