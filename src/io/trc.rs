//! TRC (Motion Analysis track row column) reading and writing.
//!
//! A tab-separated text format: a `PathFileType` line, a line of header keys and one of
//! values (`DataRate`, `NumFrames`, `NumMarkers`, `Units`, ...), a line of marker labels
//! (each followed by two empty fields), a line of `X1 Y1 Z1 ...`, then one row per frame
//! starting with the frame number and time. Missing markers are empty fields. Written by hand:
//! there is no maintained TRC crate, and the format is a few dozen lines.

use super::atomic::write_atomic;
use super::{IoError, LoadOptions, SaveOptions, read_bytes};
use crate::model::{LengthUnit, MarkerIndex, Recording, SourceInfo};
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

pub fn read(path: &Path, opts: &LoadOptions) -> Result<Recording, IoError> {
    let bytes = read_bytes(path)?;
    let text = String::from_utf8_lossy(&bytes);
    parse(&text, opts).map_err(|p| IoError::format(path, p))
}

pub fn parse(text: &str, opts: &LoadOptions) -> Result<Recording, String> {
    let mut lines = text.lines().map(|l| l.trim_end_matches('\r'));
    let first = lines.next().ok_or("the file is empty")?;
    if !first.starts_with("PathFileType") {
        return Err("not a TRC file: the first line does not start with PathFileType".into());
    }
    let keys: Vec<&str> = lines
        .next()
        .ok_or("no header keys line")?
        .split('\t')
        .collect();
    let values: Vec<&str> = lines
        .next()
        .ok_or("no header values line")?
        .split('\t')
        .collect();
    let header: HashMap<String, String> = keys
        .iter()
        .zip(values.iter())
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_owned()))
        .collect();
    let num = |k: &str| header.get(k).and_then(|v| v.parse::<f64>().ok());
    let rate_hz = opts
        .rate_hz
        .or_else(|| num("datarate"))
        .or_else(|| num("camerarate"))
        .ok_or("the header has no DataRate")?;
    let units = match opts.units {
        Some(u) => u,
        None => {
            let u = header.get("units").map(String::as_str).unwrap_or("mm");
            LengthUnit::parse(u).ok_or_else(|| format!("unknown Units \"{u}\""))?
        }
    };
    let label_line = lines.next().ok_or("no marker label line")?;
    let _xyz_line = lines.next().ok_or("no X1 Y1 Z1 line")?;
    let mut labels: Vec<String> = label_line
        .split('\t')
        .skip(2)
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(str::to_owned)
        .collect();
    let mut warnings = Vec::new();
    let declared = num("nummarkers").map(|v| v as usize);
    let markers = declared.unwrap_or(labels.len()).max(labels.len());
    if let Some(d) = declared
        && d > labels.len()
    {
        warnings.push(format!(
            "NumMarkers is {d} but only {} markers are labelled; the others are named by number",
            labels.len()
        ));
    }
    for i in labels.len()..markers {
        labels.push(format!("M{}", i + 1));
    }

    let mut positions: Vec<[f32; 3]> = Vec::new();
    let mut first_frame = None;
    let mut extra_rows = 0usize;
    let to_mm = units.mm_per_unit();
    for (row, line) in lines.enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split('\t').collect();
        if first_frame.is_none() {
            first_frame = fields.first().and_then(|f| f.trim().parse::<i64>().ok());
        }
        let values_in_row = fields
            .iter()
            .skip(2)
            .rposition(|f| !f.trim().is_empty())
            .map_or(0, |i| i + 1);
        if values_in_row > markers * 3 {
            extra_rows += 1;
        }
        for m in 0..markers {
            let get = |k: usize| fields.get(2 + 3 * m + k).map(|s| s.trim()).unwrap_or("");
            let (x, y, z) = (get(0), get(1), get(2));
            if x.is_empty() || y.is_empty() || z.is_empty() {
                positions.push([f32::NAN; 3]);
                continue;
            }
            let parse = |s: &str| {
                s.parse::<f64>()
                    .map_err(|_| format!("row {}: \"{s}\" is not a number", row + 6))
            };
            let p = [parse(x)?, parse(y)?, parse(z)?];
            positions.push(p.map(|v| (v * to_mm) as f32));
        }
    }
    if extra_rows > 0 {
        warnings.push(format!(
            "{extra_rows} rows hold values beyond the {markers} declared markers; those values were ignored"
        ));
    }
    if let Some(n) = num("numframes") {
        let got = positions.len() / markers.max(1);
        if n as usize != got {
            warnings.push(format!("NumFrames is {n} but the file holds {got} rows"));
        }
    }
    let mut source = SourceInfo::new("trc", units);
    source.first_frame = first_frame.unwrap_or(1);
    source.warnings = warnings;
    // Exact zeros are missing, as in C3D.
    for p in positions.iter_mut() {
        if *p == [0.0; 3] {
            *p = [f32::NAN; 3];
        }
    }
    Recording::from_positions_mm(rate_hz, labels, positions, source).map_err(|e| e.to_string())
}

/// Writes a TRC file atomically.
pub fn write(rec: &Recording, path: &Path, opts: &SaveOptions) -> Result<(), IoError> {
    let name = path
        .file_name()
        .unwrap_or_default()
        .to_string_lossy()
        .into_owned();
    write_atomic(path, opts.backup, |w| write_to(rec, &name, opts.units, w))
}

fn write_to(
    rec: &Recording,
    name: &str,
    units: LengthUnit,
    w: &mut dyn Write,
) -> std::io::Result<()> {
    let n = rec.markers();
    writeln!(w, "PathFileType\t4\t(X/Y/Z)\t{name}")?;
    writeln!(
        w,
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames"
    )?;
    let rate = rec.rate_hz();
    writeln!(
        w,
        "{rate}\t{rate}\t{}\t{n}\t{}\t{rate}\t1\t{}",
        rec.frames(),
        units.symbol(),
        rec.frames()
    )?;
    write!(w, "Frame#\tTime")?;
    for l in rec.labels() {
        write!(w, "\t{l}\t\t")?;
    }
    writeln!(w)?;
    write!(w, "\t")?;
    for i in 1..=n {
        write!(w, "\tX{i}\tY{i}\tZ{i}")?;
    }
    writeln!(w)?;
    writeln!(w)?;
    let per = 1.0 / units.mm_per_unit();
    let mut buf = ryu::Buffer::new();
    for f in 0..rec.frames() {
        write!(w, "{}\t{}", f + 1, buf.format(f as f64 / rate))?;
        for m in 0..n {
            match rec.position_mm(f, MarkerIndex(m)) {
                Some(p) => {
                    for v in p {
                        w.write_all(b"\t")?;
                        w.write_all(buf.format((v as f64 * per) as f32).as_bytes())?;
                    }
                }
                None => w.write_all(b"\t\t\t")?,
            }
        }
        w.write_all(b"\n")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let labels = vec!["a".to_owned(), "b".to_owned()];
        let pos = vec![
            [1.0, 2.0, 3.0],
            [f32::NAN; 3],
            [4.5, 5.0, 6.0],
            [7.0, 8.0, 9.0],
        ];
        let r = Recording::from_positions_mm(
            100.0,
            labels,
            pos,
            SourceInfo::new("t", LengthUnit::Millimetres),
        )
        .unwrap();
        let mut out = Vec::new();
        write_to(&r, "x.trc", LengthUnit::Metres, &mut out).unwrap();
        let back = parse(std::str::from_utf8(&out).unwrap(), &LoadOptions::default()).unwrap();
        assert_eq!(back.labels(), r.labels());
        assert_eq!(back.frames(), 2);
        assert_eq!(back.source.units, LengthUnit::Metres);
        assert_eq!(back.position_mm(0, MarkerIndex(1)), None);
        let p = back.position_mm(1, MarkerIndex(0)).unwrap();
        assert!((p[0] - 4.5).abs() < 1e-4);
    }

    #[test]
    fn bad_input() {
        assert!(parse("", &LoadOptions::default()).is_err());
        assert!(parse("hello\nworld", &LoadOptions::default()).is_err());
        let t =
            "PathFileType\t4\nDataRate\tNumMarkers\n100\t1\nFrame#\tTime\ta\nx\n1\t0\tone\t2\t3\n";
        let e = parse(t, &LoadOptions::default()).unwrap_err();
        assert!(e.contains("\"one\" is not a number"), "{e}");
    }
}
