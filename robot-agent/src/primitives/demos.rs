//! Demonstrations: loading (CSV, JSON, NumPy `.npy` / `.npz`) and validation (method.md §2).
//!
//! A demo is an `N_m × (1 + O)` array: column 0 is time `s` (same scaling as the reference grid,
//! default `[0, 1]`), columns `1..=O` the outputs (`O = 2` positions in m, or `O = 6` poses
//! `[x y z a_z a_y a_x]` in m / rad).
//!
//! Formats:
//! * **CSV** — one demo per file; comma (or whitespace/semicolon) separated numbers, an optional
//!   non-numeric header line, `#` comments and blank lines ignored.
//! * **JSON** — a list of demos (each a list of rows) or an object `{"demos": [...]}`.
//! * **`.npy`** — `f8` or `f4` little-endian, C or Fortran order; a 2-D array is one demo,
//!   a 3-D array `M × N × (1+O)` is `M` demos.
//! * **`.npz`** — a zip of `.npy` members (stored or deflated), each member as above, in
//!   archive order.
//!
//! Errors name the file, the demo (0-based within the file) and the 1-based data row.

use nalgebra::DMatrix;
use std::io::Read;
use std::path::{Path, PathBuf};

use super::error::{PrimitiveError, Result};

/// A validated set of demonstrations.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoSet {
    /// The demos, each `N_m × (1 + O)` (time first).
    pub demos: Vec<DMatrix<f64>>,
    /// Where each demo came from: `(file, index within the file)`.
    pub sources: Vec<(PathBuf, usize)>,
}

fn parse_err(file: &Path, demo: Option<usize>, row: Option<usize>, msg: impl Into<String>) -> PrimitiveError {
    PrimitiveError::Parse { file: file.to_path_buf(), demo, row, msg: msg.into() }
}

fn io_err(file: &Path, e: std::io::Error) -> PrimitiveError {
    PrimitiveError::Io { file: file.to_path_buf(), source: e }
}

impl DemoSet {
    /// Demonstrations compiled into the binary (`include_str!` of committed CSV files with a
    /// header line, all numeric, the same columns each), labelled `label`. Panics on bad data:
    /// the files are part of the source and tested.
    pub fn committed_csv(texts: &[&str], label: &str) -> Self {
        let arrays = texts
            .iter()
            .map(|text| {
                let rows: Vec<Vec<f64>> = text
                    .lines()
                    .skip(1)
                    .filter(|l| !l.trim().is_empty())
                    .map(|l| {
                        l.split(',')
                            .map(|v| v.trim().parse::<f64>().expect("committed demo is numeric"))
                            .collect()
                    })
                    .collect();
                let cols = rows.first().map_or(0, Vec::len);
                DMatrix::from_fn(rows.len(), cols, |i, j| rows[i][j])
            })
            .collect();
        Self::from_arrays(arrays, label).expect("committed demos are valid")
    }

    /// Loads every file (format by extension: `.csv`, `.json`, `.npy`, `.npz`) and validates.
    pub fn load<P: AsRef<Path>>(paths: &[P]) -> Result<Self> {
        let mut demos = Vec::new();
        let mut sources = Vec::new();
        for p in paths {
            let p = p.as_ref();
            let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
            let arrays = match ext.as_str() {
                "csv" | "txt" => vec![load_csv(p)?],
                "json" => load_json(p)?,
                "npy" => load_npy(p)?,
                "npz" => load_npz(p)?,
                _ => {
                    return Err(parse_err(
                        p,
                        None,
                        None,
                        format!("unknown demo file extension `.{ext}` (csv, json, npy, npz)"),
                    ))
                }
            };
            for (i, a) in arrays.into_iter().enumerate() {
                demos.push(a);
                sources.push((p.to_path_buf(), i));
            }
        }
        let set = Self { demos, sources };
        set.validate()?;
        Ok(set)
    }

    /// Builds from in-memory arrays (e.g. a case file's `demos`), `label` standing in for the file.
    pub fn from_arrays(arrays: Vec<DMatrix<f64>>, label: &str) -> Result<Self> {
        let sources = (0..arrays.len()).map(|i| (PathBuf::from(label), i)).collect();
        let set = Self { demos: arrays, sources };
        set.validate()?;
        Ok(set)
    }

    /// Validates: at least 2 demos, each with ≥ 2 rows and ≥ 2 columns, equal column counts,
    /// finite values, strictly increasing time.
    pub fn validate(&self) -> Result<()> {
        if self.demos.len() < 2 {
            return Err(PrimitiveError::TooFew(format!(
                "need at least 2 demonstrations, found {}",
                self.demos.len()
            )));
        }
        let cols = self.demos[0].ncols();
        for (k, d) in self.demos.iter().enumerate() {
            let (file, demo) = &self.sources[k];
            if d.ncols() != cols || d.ncols() < 2 {
                return Err(PrimitiveError::DemoDims {
                    file: file.clone(),
                    demo: *demo,
                    row: 1,
                    expected: cols.max(2),
                    found: d.ncols(),
                });
            }
            if d.nrows() < 2 {
                return Err(PrimitiveError::TooFew(format!(
                    "{}: demo {demo} has {} rows, need at least 2",
                    file.display(),
                    d.nrows()
                )));
            }
            for i in 0..d.nrows() {
                for j in 0..d.ncols() {
                    let v = d[(i, j)];
                    if !v.is_finite() {
                        return Err(PrimitiveError::NonFinite {
                            file: file.clone(),
                            demo: *demo,
                            row: i + 1,
                            col: j + 1,
                            value: v,
                        });
                    }
                }
                if i > 0 && !(d[(i, 0)] > d[(i - 1, 0)]) {
                    return Err(PrimitiveError::NonMonotoneTime {
                        file: file.clone(),
                        demo: *demo,
                        row: i + 1,
                        t: d[(i, 0)],
                        prev: d[(i - 1, 0)],
                    });
                }
            }
        }
        Ok(())
    }

    /// Output dimension `O`.
    pub fn o(&self) -> usize {
        self.demos[0].ncols() - 1
    }

    /// All samples stacked as rows `[s, η]` (`Σ N_m × (1+O)`), the EM data matrix of §2.
    pub fn data_matrix(&self) -> DMatrix<f64> {
        let rows: usize = self.demos.iter().map(|d| d.nrows()).sum();
        let cols = self.demos[0].ncols();
        let mut out = DMatrix::zeros(rows, cols);
        let mut r0 = 0;
        for d in &self.demos {
            out.view_mut((r0, 0), (d.nrows(), cols)).copy_from(d);
            r0 += d.nrows();
        }
        out
    }

    /// The time column of the first demo (the GMR grid of §3 by default).
    pub fn time_grid(&self) -> Vec<f64> {
        self.demos[0].column(0).iter().copied().collect()
    }
}

/// Rows (each a list of numbers) to a matrix; ragged rows give [`PrimitiveError::DemoDims`].
pub fn rows_to_matrix(rows: &[Vec<f64>], file: &Path, demo: usize) -> Result<DMatrix<f64>> {
    let cols = rows.first().map_or(0, |r| r.len());
    for (i, r) in rows.iter().enumerate() {
        if r.len() != cols {
            return Err(PrimitiveError::DemoDims {
                file: file.to_path_buf(),
                demo,
                row: i + 1,
                expected: cols,
                found: r.len(),
            });
        }
    }
    Ok(DMatrix::from_fn(rows.len(), cols, |i, j| rows[i][j]))
}

/// Loads one demo from a CSV file.
pub fn load_csv(path: &Path) -> Result<DMatrix<f64>> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    let mut rows: Vec<Vec<f64>> = Vec::new();
    let mut header_allowed = true;
    for line in text.lines() {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> =
            l.split(|c: char| c == ',' || c == ';' || c.is_whitespace()).filter(|f| !f.is_empty()).collect();
        let parsed: std::result::Result<Vec<f64>, _> = fields.iter().map(|f| f.parse::<f64>()).collect();
        match parsed {
            Ok(v) => {
                rows.push(v);
                header_allowed = false;
            }
            Err(_) if header_allowed => header_allowed = false,
            Err(e) => {
                return Err(parse_err(
                    path,
                    Some(0),
                    Some(rows.len() + 1),
                    format!("not a number: {e} in `{l}`"),
                ))
            }
        }
    }
    rows_to_matrix(&rows, path, 0)
}

fn json_demo(v: &serde_json::Value, file: &Path, demo: usize) -> Result<DMatrix<f64>> {
    let rows =
        v.as_array().ok_or_else(|| parse_err(file, Some(demo), None, "a demo must be a list of rows"))?;
    let mut out = Vec::with_capacity(rows.len());
    for (i, r) in rows.iter().enumerate() {
        let r = r
            .as_array()
            .ok_or_else(|| parse_err(file, Some(demo), Some(i + 1), "a row must be a list of numbers"))?;
        let mut row = Vec::with_capacity(r.len());
        for x in r {
            // JSON has no NaN/Inf: null stands for a missing (non-finite) value.
            row.push(match x {
                serde_json::Value::Null => f64::NAN,
                _ => x
                    .as_f64()
                    .ok_or_else(|| parse_err(file, Some(demo), Some(i + 1), format!("not a number: {x}")))?,
            });
        }
        out.push(row);
    }
    rows_to_matrix(&out, file, demo)
}

/// Demos from a parsed JSON value: a list of demos or `{"demos": [...]}`.
pub fn demos_from_json(v: &serde_json::Value, file: &Path) -> Result<Vec<DMatrix<f64>>> {
    let list = match v {
        serde_json::Value::Object(o) => {
            o.get("demos").ok_or_else(|| parse_err(file, None, None, "object without key `demos`"))?
        }
        _ => v,
    };
    let list = list
        .as_array()
        .ok_or_else(|| parse_err(file, None, None, "`demos` must be a list of N×(1+O) arrays"))?;
    list.iter().enumerate().map(|(i, d)| json_demo(d, file, i)).collect()
}

/// Loads the demos of a JSON file.
pub fn load_json(path: &Path) -> Result<Vec<DMatrix<f64>>> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| parse_err(path, None, Some(e.line()), e.to_string()))?;
    demos_from_json(&v, path)
}

/// A parsed `.npy` array: shape and data in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    /// Shape.
    pub shape: Vec<usize>,
    /// Values in C (row-major) order.
    pub data: Vec<f64>,
}

/// Parses a `.npy` byte buffer (`f8`/`f4` little-endian, C or Fortran order).
pub fn parse_npy(bytes: &[u8], file: &Path) -> Result<NpyArray> {
    let bad = |m: &str| parse_err(file, None, None, format!("npy: {m}"));
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("missing magic string"));
    }
    let major = bytes[6];
    let (hlen, hstart) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(bad("truncated header"));
            }
            (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
        }
        v => return Err(bad(&format!("unsupported format version {v}"))),
    };
    if bytes.len() < hstart + hlen {
        return Err(bad("truncated header"));
    }
    let header = std::str::from_utf8(&bytes[hstart..hstart + hlen]).map_err(|_| bad("header is not text"))?;
    let field = |key: &str| -> Option<&str> {
        let i = header.find(&format!("'{key}'"))?;
        let rest = &header[i + key.len() + 2..];
        let rest = rest.trim_start().strip_prefix(':')?.trim_start();
        Some(rest)
    };
    let descr = field("descr").ok_or_else(|| bad("no descr"))?;
    let descr = descr.trim_start_matches(['\'', '"']);
    let descr = &descr[..descr.find(['\'', '"']).ok_or_else(|| bad("bad descr"))?];
    let width = match descr {
        "<f8" => 8,
        "<f4" => 4,
        d => return Err(bad(&format!("unsupported dtype `{d}` (need little-endian f8 or f4)"))),
    };
    let fortran = field("fortran_order").ok_or_else(|| bad("no fortran_order"))?.starts_with("True");
    let shape_s = field("shape").ok_or_else(|| bad("no shape"))?;
    let shape_s = shape_s.strip_prefix('(').ok_or_else(|| bad("bad shape"))?;
    let shape_s = &shape_s[..shape_s.find(')').ok_or_else(|| bad("bad shape"))?];
    let shape: Vec<usize> = shape_s
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| bad("bad shape entry")))
        .collect::<Result<_>>()?;
    let body = &bytes[hstart + hlen..];
    // Overflow-free: a crafted shape whose product does not fit is a named error, not a panic.
    let count = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    let need = count.and_then(|c| c.checked_mul(width));
    let (Some(count), Some(need)) = (count, need) else {
        return Err(bad(&format!("shape {shape:?} holds more values than memory can address")));
    };
    if body.len() < need {
        return Err(bad(&format!("data truncated: need {need} bytes, have {}", body.len())));
    }
    let raw: Vec<f64> = (0..count)
        .map(|i| {
            let b = &body[i * width..(i + 1) * width];
            if width == 8 {
                f64::from_le_bytes(b.try_into().expect("8"))
            } else {
                f32::from_le_bytes(b.try_into().expect("4")) as f64
            }
        })
        .collect();
    let data = if fortran && shape.len() > 1 {
        // Fortran order: first index fastest. Re-order to C order.
        let mut out = vec![0.0; count];
        let nd = shape.len();
        let mut idx = vec![0usize; nd];
        for (f, v) in raw.iter().enumerate() {
            let mut rem = f;
            for k in 0..nd {
                idx[k] = rem % shape[k];
                rem /= shape[k];
            }
            let mut c = 0;
            for k in 0..nd {
                c = c * shape[k] + idx[k];
            }
            out[c] = *v;
        }
        out
    } else {
        raw
    };
    Ok(NpyArray { shape, data })
}

fn npy_to_demos(a: &NpyArray, file: &Path) -> Result<Vec<DMatrix<f64>>> {
    match a.shape.len() {
        2 => Ok(vec![DMatrix::from_row_slice(a.shape[0], a.shape[1], &a.data)]),
        3 => {
            let (m, n, c) = (a.shape[0], a.shape[1], a.shape[2]);
            Ok((0..m).map(|k| DMatrix::from_row_slice(n, c, &a.data[k * n * c..(k + 1) * n * c])).collect())
        }
        d => Err(parse_err(
            file,
            None,
            None,
            format!("npy: expected a 2-D (one demo) or 3-D (M demos) array, got {d}-D"),
        )),
    }
}

/// Loads the demos of a `.npy` file.
pub fn load_npy(path: &Path) -> Result<Vec<DMatrix<f64>>> {
    let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
    npy_to_demos(&parse_npy(&bytes, path)?, path)
}

/// Loads the demos of a `.npz` file (each member in archive order).
pub fn load_npz(path: &Path) -> Result<Vec<DMatrix<f64>>> {
    let f = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
    let mut zip = zip::ZipArchive::new(f).map_err(|e| parse_err(path, None, None, format!("npz: {e}")))?;
    let mut out = Vec::new();
    for i in 0..zip.len() {
        let mut member = zip.by_index(i).map_err(|e| parse_err(path, None, None, format!("npz: {e}")))?;
        if !member.name().ends_with(".npy") {
            continue;
        }
        let mut bytes = Vec::new();
        member.read_to_end(&mut bytes).map_err(|e| io_err(path, e))?;
        let name = member.name().to_string();
        let arr = parse_npy(&bytes, &path.join(&name))?;
        out.extend(npy_to_demos(&arr, path)?);
    }
    if out.is_empty() {
        return Err(parse_err(path, None, None, "npz: no .npy members"));
    }
    Ok(out)
}
