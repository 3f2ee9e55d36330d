//! CSV and TSV marker tables.
//!
//! Layout (README.md documents it for users):
//!
//! ```text
//! # rate_hz: 480          optional metadata lines: rate_hz, units (m, cm, mm)
//! # units: m
//! frame,time_s,HeadC1_x,HeadC1_y,HeadC1_z,HeadC2_x,...
//! 1,0,0.1012,1.5531,0.2210,...
//! ```
//!
//! The delimiter is a comma, a tab or a semicolon (whichever the header line uses). Marker
//! columns come in x, y, z triples named `LABEL_x` (also `LABEL.x`, `LABEL:x`, `LABEL x`, any
//! case); an optional fourth column `LABEL_conf` marks a sample missing where it is <= 0
//! (PhaseSpace's confidence), `LABEL_residual` where it is < 0 (C3D's residual). `frame`
//! and `time`/`time_s` columns are optional. An empty field or NaN is missing, and so is an
//! exact (0, 0, 0). The rate comes from `--rate-hz`, the `rate_hz` line, or the time column,
//! in that order; without any of them reading fails rather than guessing. The unit comes from
//! `--units`, the `units` line, or is guessed (metres or millimetres) from the body's size,
//! with a warning.

use super::atomic::write_atomic;
use super::{IoError, LoadOptions, SaveOptions, read_bytes};
use crate::model::stats::{median, median_frame_extent};
use crate::model::{LengthUnit, MarkerIndex, Recording, SourceInfo};
use std::io::Write;
use std::path::Path;

pub fn read(path: &Path, opts: &LoadOptions) -> Result<Recording, IoError> {
    let bytes = read_bytes(path)?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|e| IoError::format(path, format!("not UTF-8 text: {e}")))?;
    parse(text, opts).map_err(|p| IoError::format(path, p))
}

enum Extra {
    Conf,
    Residual,
}

struct MarkerCols {
    label: String,
    xyz: [usize; 3],
    extra: Option<(usize, Extra)>,
}

fn split_suffix(col: &str) -> Option<(&str, String)> {
    let i = col.rfind(['_', '.', ':', ' '])?;
    let base = col[..i].trim();
    if base.is_empty() {
        return None;
    }
    Some((base, col[i + 1..].trim().to_ascii_lowercase()))
}

pub fn parse(text: &str, opts: &LoadOptions) -> Result<Recording, String> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut meta_rate = None;
    let mut meta_units = None;
    let mut body_start = 0;
    for line in text.split_inclusive('\n') {
        let t = line.trim();
        if let Some(c) = t.strip_prefix('#') {
            if let Some((k, v)) = c.split_once([':', '=']) {
                let v = v.trim();
                match k.trim().to_ascii_lowercase().as_str() {
                    "rate_hz" | "rate" | "srate" => {
                        meta_rate = Some(
                            v.parse::<f64>()
                                .map_err(|_| format!("bad rate_hz \"{v}\""))?,
                        )
                    }
                    "units" | "unit" => {
                        meta_units = Some(
                            LengthUnit::parse(v).ok_or_else(|| format!("unknown units \"{v}\""))?,
                        )
                    }
                    _ => {}
                }
            }
            body_start += line.len();
        } else if t.is_empty() {
            body_start += line.len();
        } else {
            break;
        }
    }
    let body = &text[body_start..];
    let header_line = body.lines().next().ok_or("no header line")?;
    let delimiter = [b'\t', b';', b',']
        .into_iter()
        .max_by_key(|d| header_line.bytes().filter(|b| b == d).count())
        .unwrap_or(b',');
    let mut reader = csv::ReaderBuilder::new()
        .delimiter(delimiter)
        .flexible(true)
        .trim(csv::Trim::All)
        .from_reader(body.as_bytes());
    let header: Vec<String> = reader
        .headers()
        .map_err(|e| format!("bad header line: {e}"))?
        .iter()
        .map(str::to_owned)
        .collect();

    let mut time_col = None;
    let mut markers: Vec<MarkerCols> = Vec::new();
    let mut warnings = Vec::new();
    let mut i = 0;
    while i < header.len() {
        let lower = header[i].to_ascii_lowercase();
        if matches!(lower.as_str(), "frame" | "frame#" | "frames" | "sample") {
            i += 1;
            continue;
        }
        if matches!(
            lower.as_str(),
            "time" | "time_s" | "t" | "time (s)" | "seconds"
        ) {
            time_col = Some(i);
            i += 1;
            continue;
        }
        let triple = (i + 2 < header.len())
            .then(|| {
                let a = split_suffix(&header[i])?;
                let b = split_suffix(&header[i + 1])?;
                let c = split_suffix(&header[i + 2])?;
                (a.1 == "x" && b.1 == "y" && c.1 == "z" && a.0 == b.0 && b.0 == c.0)
                    .then(|| a.0.to_owned())
            })
            .flatten();
        match triple {
            Some(label) => {
                let mut m = MarkerCols {
                    label: label.clone(),
                    xyz: [i, i + 1, i + 2],
                    extra: None,
                };
                i += 3;
                // mocapfix's own expected-error column (written with corrected data): it
                // describes fills, which a CSV cannot mark, so it is not read back.
                if header
                    .get(i)
                    .is_some_and(|h| h.eq_ignore_ascii_case(&format!("{label}_err_mm")))
                {
                    i += 1;
                }
                if let Some((base, suffix)) = header.get(i).and_then(|h| split_suffix(h))
                    && base == label
                {
                    match suffix.as_str() {
                        "conf" | "confidence" | "c" => m.extra = Some((i, Extra::Conf)),
                        "residual" | "res" => m.extra = Some((i, Extra::Residual)),
                        _ => {}
                    }
                    if m.extra.is_some() {
                        i += 1;
                    }
                }
                markers.push(m);
            }
            None => {
                warnings.push(format!(
                    "column \"{}\" is not part of an x, y, z triple and was ignored",
                    header[i]
                ));
                i += 1;
            }
        }
    }
    if markers.is_empty() {
        return Err("no marker columns: expected columns named LABEL_x, LABEL_y, LABEL_z".into());
    }

    let n = markers.len();
    let mut raw: Vec<[f32; 3]> = Vec::new();
    let mut times: Vec<f64> = Vec::new();
    let mut record = csv::StringRecord::new();
    let mut row = 1usize;
    loop {
        match reader.read_record(&mut record) {
            Ok(false) => break,
            Ok(true) => {}
            Err(e) => return Err(format!("line {}: {e}", row + 1)),
        }
        row += 1;
        if record.iter().all(|f| f.is_empty()) {
            continue;
        }
        let num = |c: usize| -> Result<Option<f64>, String> {
            let s = record.get(c).unwrap_or("");
            if s.is_empty() || s.eq_ignore_ascii_case("nan") {
                return Ok(None);
            }
            s.parse::<f64>().map(Some).map_err(|_| {
                format!(
                    "line {row}, column \"{}\": \"{s}\" is not a number",
                    header[c]
                )
            })
        };
        if let Some(t) = time_col
            && let Some(v) = num(t)?
        {
            times.push(v);
        }
        for m in &markers {
            let xyz = [num(m.xyz[0])?, num(m.xyz[1])?, num(m.xyz[2])?];
            let flagged = match &m.extra {
                Some((c, Extra::Conf)) => num(*c)?.is_some_and(|v| v <= 0.0),
                Some((c, Extra::Residual)) => num(*c)?.is_some_and(|v| v < 0.0),
                None => false,
            };
            match xyz {
                [Some(x), Some(y), Some(z)] if !(flagged || x == 0.0 && y == 0.0 && z == 0.0) => {
                    raw.push([x as f32, y as f32, z as f32])
                }
                _ => raw.push([f32::NAN; 3]),
            }
        }
    }

    let rate_hz = match opts.rate_hz.or(meta_rate) {
        Some(r) => r,
        None => {
            let mut d: Vec<f64> = times
                .windows(2)
                .map(|w| w[1] - w[0])
                .filter(|d| *d > 0.0)
                .collect();
            let step = median(&mut d).ok_or(
                "no sample rate: add a line `# rate_hz: N`, a time column, or give --rate-hz",
            )?;
            let r = 1.0 / step;
            // Times are often printed with few decimals; round to a plausible rate.
            if (r - r.round()).abs() < 0.01 * r {
                r.round()
            } else {
                r
            }
        }
    };
    let (units, guessed) = match opts.units.or(meta_units) {
        Some(u) => (u, false),
        None => {
            let u = LengthUnit::guess_from_extent(median_frame_extent(&raw, n))
                .unwrap_or(LengthUnit::Millimetres);
            warnings.push(format!(
                "no units given; guessed {u} from the body's size (override with --units)"
            ));
            (u, true)
        }
    };
    let to_mm = units.mm_per_unit() as f32;
    for p in raw.iter_mut() {
        for v in p.iter_mut() {
            *v *= to_mm;
        }
    }
    let mut source = SourceInfo::new("csv", units);
    source.units_guessed = guessed;
    source.warnings = warnings;
    Recording::from_positions_mm(
        rate_hz,
        markers.into_iter().map(|m| m.label).collect(),
        raw,
        source,
    )
    .map_err(|e| e.to_string())
}

/// Writes a CSV (or, for `.tsv`, tab-separated) file atomically.
pub fn write(rec: &Recording, path: &Path, opts: &SaveOptions) -> Result<(), IoError> {
    let tab = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("tsv"));
    write_atomic(path, opts.backup, |w| {
        write_to(rec, opts.units, if tab { b'\t' } else { b',' }, w)
    })
}

pub fn write_to(
    rec: &Recording,
    units: LengthUnit,
    delimiter: u8,
    w: &mut dyn Write,
) -> std::io::Result<()> {
    let d = delimiter as char;
    writeln!(w, "# mocapfix {}", env!("CARGO_PKG_VERSION"))?;
    writeln!(w, "# rate_hz: {}", rec.rate_hz())?;
    writeln!(w, "# units: {}", units.symbol())?;
    write!(w, "frame{d}time_s")?;
    // With expected errors, each marker has a fourth column: the fill's expected error in mm
    // (empty where measured or missing).
    let expected = rec.expected_errors_mm();
    for l in rec.labels() {
        write!(w, "{d}{l}_x{d}{l}_y{d}{l}_z")?;
        if expected.is_some() {
            write!(w, "{d}{l}_err_mm")?;
        }
    }
    writeln!(w)?;
    let per = 1.0 / units.mm_per_unit();
    let mut buf = ryu::Buffer::new();
    for f in 0..rec.frames() {
        write!(w, "{}{d}", f + 1)?;
        w.write_all(buf.format(f as f64 / rec.rate_hz()).as_bytes())?;
        for m in 0..rec.markers() {
            match rec.position_mm(f, MarkerIndex(m)) {
                Some(p) => {
                    for v in p {
                        w.write_all(&[delimiter])?;
                        w.write_all(buf.format((v as f64 * per) as f32).as_bytes())?;
                    }
                }
                None => w.write_all(&[delimiter, delimiter, delimiter])?,
            }
            if let Some(e) = expected {
                w.write_all(&[delimiter])?;
                let e = e[f * rec.markers() + m];
                if e.is_finite() {
                    w.write_all(buf.format(e).as_bytes())?;
                }
            }
        }
        w.write_all(b"\n")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Recording {
        let labels = vec!["a".to_owned(), "b".to_owned()];
        let pos = vec![
            [1.0, 2.0, 3.0],
            [f32::NAN; 3],
            [1400.5, 5.0, 1700.0],
            [7.0, 8.0, 9.0],
        ];
        Recording::from_positions_mm(
            480.0,
            labels,
            pos,
            SourceInfo::new("t", LengthUnit::Millimetres),
        )
        .unwrap()
    }

    #[test]
    fn round_trip_csv_and_tsv() {
        for d in [b',', b'\t'] {
            let mut out = Vec::new();
            write_to(&sample(), LengthUnit::Metres, d, &mut out).unwrap();
            let back = parse(std::str::from_utf8(&out).unwrap(), &LoadOptions::default()).unwrap();
            assert_eq!(back.labels(), sample().labels());
            assert_eq!(back.rate_hz(), 480.0);
            assert_eq!(back.source.units, LengthUnit::Metres);
            assert!(!back.source.units_guessed);
            assert_eq!(back.position_mm(0, MarkerIndex(1)), None);
            let p = back.position_mm(1, MarkerIndex(0)).unwrap();
            assert!((p[0] - 1400.5).abs() < 1e-3, "{p:?}");
        }
    }

    #[test]
    fn expected_errors_get_their_own_column() {
        let mut r = sample();
        r.set_expected_errors_mm(Some(vec![f32::NAN, f32::NAN, 4.5, f32::NAN]))
            .unwrap();
        let mut out = Vec::new();
        write_to(&r, LengthUnit::Millimetres, b',', &mut out).unwrap();
        let text = std::str::from_utf8(&out).unwrap();
        let lines: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
        assert_eq!(
            lines[0],
            "frame,time_s,a_x,a_y,a_z,a_err_mm,b_x,b_y,b_z,b_err_mm"
        );
        assert!(lines[2].split(',').nth(5) == Some("4.5"), "{}", lines[2]);
        assert_eq!(lines[1].split(',').nth(5), Some(""));
        // Read back: the same positions, the column taken for what it is (no warning).
        let back = parse(text, &LoadOptions::default()).unwrap();
        assert_eq!(back.labels(), r.labels());
        assert!(
            back.source.warnings.is_empty(),
            "{:?}",
            back.source.warnings
        );
        assert_eq!(
            back.position_mm(1, MarkerIndex(0)),
            r.position_mm(1, MarkerIndex(0))
        );
    }

    #[test]
    fn rate_from_time_column_and_unit_guess() {
        let t = "time,a_x,a_y,a_z,b.X,b.Y,b.Z,b.conf\n0,0.1,0.2,1.7,0.3,0.1,0.1,1\n0.01,0.1,0.2,1.7,0.3,0.1,0.1,-1\n0.02,,,,0.3,0.1,0.1,1\n";
        let r = parse(t, &LoadOptions::default()).unwrap();
        assert_eq!(r.rate_hz(), 100.0);
        assert_eq!(r.source.units, LengthUnit::Metres);
        assert!(r.source.units_guessed);
        assert!(r.is_valid(0, MarkerIndex(1)));
        assert!(!r.is_valid(1, MarkerIndex(1)), "conf -1 is missing");
        assert!(!r.is_valid(2, MarkerIndex(0)), "empty is missing");
        assert_eq!(r.position_mm(0, MarkerIndex(0)).unwrap()[2], 1700.0);
    }

    #[test]
    fn errors_are_clear() {
        let e = parse("a_x,a_y,a_z\n1,2,3\n", &LoadOptions::default()).unwrap_err();
        assert!(e.contains("no sample rate"), "{e}");
        let e = parse("# rate_hz: 10\nfoo,bar\n1,2\n", &LoadOptions::default()).unwrap_err();
        assert!(e.contains("no marker columns"), "{e}");
        let e = parse(
            "# rate_hz: 10\na_x,a_y,a_z\n1,x,3\n",
            &LoadOptions::default(),
        )
        .unwrap_err();
        assert!(e.contains("line 2") && e.contains("\"x\""), "{e}");
        assert!(parse("", &LoadOptions::default()).is_err());
    }
}
