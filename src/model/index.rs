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

/// Parses a 1-based list as the lab writes it: numbers and ranges, separated by commas or
/// spaces ("8-11, 21 27"). Errors name the entry at fault.
pub fn parse_list(text: &str) -> Result<Vec<MarkerIndex>, String> {
    let mut out = Vec::new();
    for item in text
        .split(|c: char| c == ',' || c.is_whitespace())
        .filter(|s| !s.is_empty())
    {
        let number = |s: &str| -> Result<MarkerIndex, String> {
            let n: usize = s
                .trim()
                .parse()
                .map_err(|_| format!("'{s}' is not a marker number"))?;
            MarkerIndex::from_one_based(n).ok_or_else(|| "marker numbers start at 1".to_string())
        };
        match item.split_once('-') {
            Some((a, b)) => {
                let (a, b) = (number(a)?, number(b)?);
                if b < a {
                    return Err(format!("'{item}' runs backwards"));
                }
                out.extend((a.0..=b.0).map(MarkerIndex));
            }
            None => out.push(number(item)?),
        }
    }
    let mut seen = std::collections::HashSet::new();
    if let Some(d) = out.iter().find(|m| !seen.insert(**m)) {
        return Err(format!("marker {d} is listed twice"));
    }
    Ok(out)
}

/// Formats markers as a 1-based list with ranges ("8-11, 21, 27"), the inverse of
/// [`parse_list`].
pub fn format_list(markers: &[MarkerIndex]) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut i = 0;
    while i < markers.len() {
        let mut j = i;
        while j + 1 < markers.len() && markers[j + 1].0 == markers[j].0 + 1 {
            j += 1;
        }
        parts.push(if j > i + 1 {
            format!("{}-{}", markers[i], markers[j])
        } else if j == i + 1 {
            format!("{}, {}", markers[i], markers[j])
        } else {
            markers[i].to_string()
        });
        i = j + 1;
    }
    parts.join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_parse_and_format_one_based() {
        let torso = parse_list("8-11, 21 27").unwrap();
        assert_eq!(
            torso.iter().map(|m| m.0).collect::<Vec<_>>(),
            vec![7, 8, 9, 10, 20, 26]
        );
        assert_eq!(format_list(&torso), "8-11, 21, 27");
        assert_eq!(format_list(&parse_list("1,2").unwrap()), "1, 2");
        assert!(parse_list("0").unwrap_err().contains("start at 1"));
        assert!(parse_list("3-1").unwrap_err().contains("backwards"));
        assert!(parse_list("1, x").unwrap_err().contains("'x'"));
        assert!(parse_list("2, 1-3").unwrap_err().contains("twice"));
        assert_eq!(parse_list("").unwrap(), vec![]);
    }

    #[test]
    fn one_based_round_trip() {
        assert_eq!(MarkerIndex::from_one_based(0), None);
        let m = MarkerIndex::from_one_based(22).unwrap();
        assert_eq!(m.zero_based(), 21);
        assert_eq!(m.one_based(), 22);
        assert_eq!(m.to_string(), "22");
    }
}
