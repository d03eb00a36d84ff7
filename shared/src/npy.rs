//! NumPy `.npy` files (format versions 1, 2 and 3): reading float32 and float64 arrays of any
//! rank in C or Fortran order (returned in C order as f64), and writing float32 arrays in C
//! order. Errors say what is wrong: bad magic, an unsupported dtype, a malformed header (or one
//! with more than [`MAX_DIMS`] axes), or a payload shorter than the shape needs.

use std::path::Path;

/// An array read from a `.npy` file, in C (row-major) order.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    /// Extent per axis.
    pub shape: Vec<usize>,
    /// Values, C order (last index fastest).
    pub data: Vec<f64>,
    /// The file's dtype, e.g. `<f4`.
    pub dtype: String,
}

/// What is wrong with a `.npy` file.
#[derive(Debug, thiserror::Error)]
pub enum NpyError {
    /// Not a `.npy` file.
    #[error("not a .npy file (bad magic)")]
    Magic,
    /// A format version this reader does not know.
    #[error("unsupported .npy format version {0}.{1}")]
    Version(u8, u8),
    /// The header dictionary is malformed.
    #[error("malformed .npy header: {0}")]
    Header(String),
    /// The dtype is not float32 or float64.
    #[error("unsupported dtype {0:?}: need float32 ('<f4') or float64 ('<f8')")]
    Dtype(String),
    /// The payload is shorter than the shape needs.
    #[error("truncated .npy data: shape {shape:?} needs {need} bytes, found {found}")]
    Truncated {
        /// Shape from the header.
        shape: Vec<usize>,
        /// Payload bytes needed.
        need: usize,
        /// Payload bytes present.
        found: usize,
    },
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
}

const MAGIC: &[u8; 6] = b"\x93NUMPY";

/// Most axes accepted in a shape (NumPy's own limit, `NPY_MAXDIMS`, is 64). Reordering a
/// Fortran-order array costs its rank for every value, so an unbounded rank would let a small
/// file of unit axes cost quadratic time.
pub const MAX_DIMS: usize = 64;

/// Parses `.npy` bytes.
pub fn read(bytes: &[u8]) -> Result<NpyArray, NpyError> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(NpyError::Magic);
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let (header_len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(NpyError::Header(
                    "file ends inside the header length".into(),
                ));
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        _ => return Err(NpyError::Version(major, minor)),
    };
    let end = start
        .checked_add(header_len)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| {
            NpyError::Header(format!(
                "header of {header_len} bytes runs past the end of the file"
            ))
        })?;
    let header = std::str::from_utf8(&bytes[start..end])
        .map_err(|_| NpyError::Header("header is not text".into()))?;
    let descr = dict_value(header, "descr")?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"').to_string();
    let fortran = match dict_value(header, "fortran_order")?.as_str() {
        "True" => true,
        "False" => false,
        other => return Err(NpyError::Header(format!("fortran_order is {other:?}"))),
    };
    let shape_text = dict_value(header, "shape")?;
    let inner = shape_text
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or_else(|| NpyError::Header(format!("shape {shape_text:?} is not a tuple")))?;
    let shape = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| NpyError::Header(format!("shape entry {s:?} is not a size")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    if shape.len() > MAX_DIMS {
        return Err(NpyError::Header(format!(
            "shape has {} axes, above the limit of {MAX_DIMS}",
            shape.len()
        )));
    }
    let (size, big_endian) = match descr.as_str() {
        "<f4" | "=f4" => (4, false),
        ">f4" => (4, true),
        "<f8" | "=f8" => (8, false),
        ">f8" => (8, true),
        _ => return Err(NpyError::Dtype(descr)),
    };
    let count = shape
        .iter()
        .try_fold(1usize, |a, &b| a.checked_mul(b))
        .ok_or_else(|| NpyError::Header("shape overflows".into()))?;
    let need = count
        .checked_mul(size)
        .ok_or_else(|| NpyError::Header("shape overflows".into()))?;
    let payload = &bytes[end..];
    if payload.len() < need {
        return Err(NpyError::Truncated {
            shape,
            need,
            found: payload.len(),
        });
    }
    let mut values: Vec<f64> = payload[..need]
        .chunks_exact(size)
        .map(|c| match (size, big_endian) {
            (4, false) => f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            (4, true) => f64::from(f32::from_be_bytes([c[0], c[1], c[2], c[3]])),
            (_, false) => f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]),
            (_, true) => f64::from_be_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]),
        })
        .collect();
    if fortran && shape.len() > 1 {
        values = fortran_to_c(&values, &shape);
    }
    Ok(NpyArray {
        shape,
        data: values,
        dtype: descr,
    })
}

/// Reads a `.npy` file.
pub fn read_file(path: &Path) -> Result<NpyArray, NpyError> {
    let bytes = std::fs::read(path).map_err(|source| NpyError::Io {
        path: path.display().to_string(),
        source,
    })?;
    read(&bytes)
}

/// Serialises a float32 array in C order (format version 1.0).
pub fn write_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    debug_assert_eq!(shape.iter().product::<usize>(), data.len());
    let dims: Vec<String> = shape.iter().map(|s| s.to_string()).collect();
    let tuple = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {tuple}, }}");
    let total = MAGIC.len() + 4 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + 4 * data.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Writes a float32 array in C order to a file.
pub fn write_file_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), NpyError> {
    std::fs::write(path, write_f32(shape, data)).map_err(|source| NpyError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// The text of `key`'s value in a Python dict literal (up to the next top-level comma).
fn dict_value(header: &str, key: &str) -> Result<String, NpyError> {
    let quoted = [format!("'{key}'"), format!("\"{key}\"")];
    let pos = quoted
        .iter()
        .find_map(|q| header.find(q.as_str()).map(|p| p + q.len()))
        .ok_or_else(|| NpyError::Header(format!("no {key:?} entry")))?;
    let rest = header[pos..].trim_start();
    let rest = rest
        .strip_prefix(':')
        .ok_or_else(|| NpyError::Header(format!("no ':' after {key:?}")))?
        .trim_start();
    let mut depth = 0i32;
    for (i, ch) in rest.char_indices() {
        match ch {
            '(' | '[' => depth += 1,
            ')' | ']' => depth -= 1,
            ',' | '}' if depth == 0 => return Ok(rest[..i].trim().to_string()),
            _ => {}
        }
    }
    Err(NpyError::Header(format!("unterminated {key:?} entry")))
}

fn fortran_to_c(values: &[f64], shape: &[usize]) -> Vec<f64> {
    let rank = shape.len();
    let mut out = vec![0.0; values.len()];
    let mut idx = vec![0usize; rank];
    for v in out.iter_mut() {
        // idx is the C-order multi-index of this output slot; find its Fortran offset.
        let mut f = 0;
        for a in (0..rank).rev() {
            f = f * shape[a] + idx[a];
        }
        *v = values[f];
        for a in (0..rank).rev() {
            idx[a] += 1;
            if idx[a] < shape[a] {
                break;
            }
            idx[a] = 0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(descr: &str, fortran: bool, shape: &str, payload: &[u8], version: u8) -> Vec<u8> {
        let mut header = format!(
            "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}",
            if fortran { "True" } else { "False" }
        );
        header.push('\n');
        let mut out = MAGIC.to_vec();
        out.extend_from_slice(&[version, 0]);
        if version == 1 {
            out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        } else {
            out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        }
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(payload);
        out
    }

    #[test]
    fn float32_round_trips_with_aligned_header() {
        let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.5).collect();
        let bytes = write_f32(&[2, 3, 4], &data);
        assert_eq!(
            bytes.iter().position(|&b| b == b'\n').map(|p| (p + 1) % 64),
            Some(0)
        );
        let a = read(&bytes).expect("valid");
        assert_eq!(a.shape, vec![2, 3, 4]);
        assert_eq!(
            a.data,
            data.iter().map(|&v| f64::from(v)).collect::<Vec<_>>()
        );
        assert_eq!(a.dtype, "<f4");
    }

    #[test]
    fn float64_fortran_order_is_returned_in_c_order() {
        // Shape (2, 3): C order [[0,1,2],[3,4,5]]; Fortran stores columns first: 0,3,1,4,2,5.
        let f: Vec<u8> = [0.0f64, 3.0, 1.0, 4.0, 2.0, 5.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let a = read(&raw("<f8", true, "(2, 3)", &f, 2)).expect("valid");
        assert_eq!(a.data, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        let b: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        assert_eq!(
            read(&raw(">f4", false, "(2,)", &b, 1)).expect("valid").data,
            vec![1.5, -2.0]
        );
    }

    #[test]
    fn bad_files_give_clear_errors() {
        assert!(matches!(read(b"PK\x03\x04 not npy"), Err(NpyError::Magic)));
        let e = read(&raw("<i4", false, "(2,)", &[0; 8], 1)).expect_err("int dtype");
        assert!(matches!(e, NpyError::Dtype(ref d) if d == "<i4"), "{e}");
        assert!(e.to_string().contains("float32"));
        let e = read(&raw("<f4", false, "(4, 4)", &[0; 60], 1)).expect_err("short");
        assert!(
            matches!(
                e,
                NpyError::Truncated {
                    need: 64,
                    found: 60,
                    ..
                }
            ),
            "{e}"
        );
        assert!(matches!(
            read(&raw("<f4", false, "(a, 4)", &[0; 64], 1)),
            Err(NpyError::Header(_))
        ));
        assert!(matches!(
            read(&raw("<f4", false, "(2,)", &[0; 8], 7)),
            Err(NpyError::Version(7, 0))
        ));
        let mut cut = write_f32(&[2], &[1.0, 2.0]);
        cut.truncate(9);
        assert!(read(&cut).is_err());
    }
}
