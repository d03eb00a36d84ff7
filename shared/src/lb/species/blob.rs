//! The versioned binary blob of a solved species lighting: header, fields, checksum.

use sha2::{Digest, Sha256};

use super::{LbKey, LbSpeciesLight, SceneLights, SunBasisField, SOLVER_VERSION};
use crate::lb::field::{LbField, Precision};
use crate::lb::lattice::Q;
use crate::lb::sun::SunForm;
use crate::lb::voxel::LatticeFrame;

impl LbSpeciesLight {
    /// Serialises to the versioned blob format (see [`Self::from_bytes`]).
    pub fn to_bytes(&self) -> Vec<u8> {
        let header = BlobHeader {
            solver_version: SOLVER_VERSION.to_string(),
            key: self.key.to_string(),
            frame: self.frame,
            sun_form: self.sun_form,
            precision: self.sky.precision(),
            basis: self.sun_basis.iter().map(|b| b.direction).collect(),
            lights: self.lights,
        };
        let json = serde_json::to_vec(&header).expect("blob header serialises to JSON");
        let mut out = Vec::new();
        out.extend_from_slice(BLOB_MAGIC);
        out.extend_from_slice(&BLOB_FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(&json);
        out.extend_from_slice(&self.sky.raw_bytes());
        for b in &self.sun_basis {
            out.extend_from_slice(&b.field.raw_bytes());
        }
        let digest: [u8; 32] = Sha256::digest(&out).into();
        out.extend_from_slice(&digest);
        out
    }

    /// Reads a blob: magic `SYLVA-LB`, format version (u32 LE), header length (u32 LE), JSON
    /// header, (1 + basis) fields of N³ × 3 values (f16 or f32, LE), sha256 of everything before.
    /// Refused: a bad checksum, a lattice outside 2..=1024 nodes a side or with a non-finite
    /// frame, basis directions out of range or repeated, a payload of another size than the
    /// header's lattice needs (checked before anything is allocated for it), NaN or infinite
    /// values.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, BlobError> {
        let fixed = BLOB_MAGIC.len() + 8;
        if bytes.len() < fixed + 32 {
            return Err(BlobError::Truncated {
                len: bytes.len(),
                need: fixed + 32,
            });
        }
        if &bytes[..BLOB_MAGIC.len()] != BLOB_MAGIC {
            return Err(BlobError::Magic);
        }
        let word = |at: usize| {
            u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
        };
        let version = word(BLOB_MAGIC.len());
        if version != BLOB_FORMAT_VERSION {
            return Err(BlobError::Version {
                found: version,
                supported: BLOB_FORMAT_VERSION,
            });
        }
        let (body, digest) = bytes.split_at(bytes.len() - 32);
        let actual: [u8; 32] = Sha256::digest(body).into();
        if actual != digest {
            return Err(BlobError::Checksum);
        }
        let json_len = word(BLOB_MAGIC.len() + 4) as usize;
        let json_end = fixed
            .checked_add(json_len)
            .filter(|&e| e <= body.len())
            .ok_or(BlobError::Truncated {
                len: bytes.len(),
                need: fixed + json_len + 32,
            })?;
        let header: BlobHeader = serde_json::from_slice(&body[fixed..json_end])
            .map_err(|e| BlobError::Header(e.to_string()))?;
        if header.solver_version != SOLVER_VERSION {
            return Err(BlobError::Header(format!(
                "solver version {:?}, this build reads {SOLVER_VERSION:?}",
                header.solver_version
            )));
        }
        let n = header.frame.n as usize;
        let spacing_ok = header.frame.spacing_m.is_finite() && header.frame.spacing_m > 0.0;
        let origin_ok = header.frame.origin_m.iter().all(|v| v.is_finite());
        if !(2..=1024).contains(&n) || !spacing_ok || !origin_ok {
            return Err(BlobError::Header(format!(
                "implausible lattice: n = {n}, spacing {} m, origin {:?} m",
                header.frame.spacing_m, header.frame.origin_m
            )));
        }
        if header.basis.iter().any(|&m| m == 0 || m >= Q) {
            return Err(BlobError::Header(format!(
                "basis directions {:?} out of range",
                header.basis
            )));
        }
        if let Some(m) = (1..header.basis.len())
            .find(|&k| header.basis[..k].contains(&header.basis[k]))
            .map(|k| header.basis[k])
        {
            return Err(BlobError::Header(format!(
                "basis direction {m} is repeated in {:?}",
                header.basis
            )));
        }
        let key_bytes =
            hex::decode(&header.key).map_err(|e| BlobError::Header(format!("key: {e}")))?;
        let key: [u8; 32] = key_bytes
            .try_into()
            .map_err(|_| BlobError::Header("key is not 32 bytes".into()))?;
        let value_bytes = match header.precision {
            Precision::F16 => 2,
            Precision::F32 => 4,
        };
        let field_bytes = n * n * n * 3 * value_bytes;
        let payload = &body[json_end..];
        let need = field_bytes * (1 + header.basis.len());
        if payload.len() != need {
            return Err(BlobError::Truncated {
                len: payload.len(),
                need,
            });
        }
        // A solve never writes NaN or infinity; such a field would fail every tile that reads it.
        let value_finite = |c: &[u8]| match header.precision {
            Precision::F16 => u16::from_le_bytes([c[0], c[1]]) & 0x7c00 != 0x7c00,
            Precision::F32 => f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_finite(),
        };
        if let Some(i) = payload
            .chunks_exact(value_bytes)
            .position(|c| !value_finite(c))
        {
            let per_field = field_bytes / value_bytes;
            return Err(BlobError::NonFinite {
                field: i / per_field,
                node: (i % per_field) / 3,
            });
        }
        let read_field = |k: usize| -> LbField {
            let raw = &payload[k * field_bytes..(k + 1) * field_bytes];
            match header.precision {
                Precision::F16 => LbField::from_raw_f16(
                    header.frame,
                    raw.chunks_exact(2)
                        .map(|c| u16::from_le_bytes([c[0], c[1]]))
                        .collect(),
                ),
                Precision::F32 => LbField::from_raw_f32(
                    header.frame,
                    raw.chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                        .collect(),
                ),
            }
        };
        let sky = read_field(0);
        let sun_basis = header
            .basis
            .iter()
            .enumerate()
            .map(|(k, &m)| SunBasisField {
                direction: m,
                field: read_field(k + 1),
            })
            .collect();
        Ok(Self {
            key: LbKey(key),
            frame: header.frame,
            sun_form: header.sun_form,
            sky,
            sun_basis,
            lights: header.lights,
        })
    }
}

const BLOB_MAGIC: &[u8; 8] = b"SYLVA-LB";
const BLOB_FORMAT_VERSION: u32 = 1;

#[derive(serde::Serialize, serde::Deserialize)]
struct BlobHeader {
    solver_version: String,
    key: String,
    frame: LatticeFrame,
    sun_form: SunForm,
    precision: Precision,
    basis: Vec<usize>,
    lights: SceneLights,
}

/// Why a blob cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    /// Shorter (or longer) than its header says.
    #[error("LB blob truncated: {len} bytes where {need} are needed")]
    Truncated {
        /// Bytes present.
        len: usize,
        /// Bytes needed.
        need: usize,
    },
    /// Not an LB blob.
    #[error("not an LB blob (bad magic)")]
    Magic,
    /// Written by another format version.
    #[error("LB blob format version {found}; this build reads version {supported}")]
    Version {
        /// Version in the blob.
        found: u32,
        /// Version this build reads.
        supported: u32,
    },
    /// Content does not match its checksum.
    #[error("LB blob is corrupt (sha256 mismatch)")]
    Checksum,
    /// The header is malformed.
    #[error("LB blob header: {0}")]
    Header(String),
    /// A field holds NaN or infinity.
    #[error(
        "LB blob field {field} (0 is the sky) holds a value that is not finite at node {node}"
    )]
    NonFinite {
        /// Which field: 0 the sky, k the k-th sun basis field.
        field: usize,
        /// The node, in the field's order (x fastest).
        node: usize,
    },
}
