//! Blob names: [`BlobDigest`] (sha256 plus size), its parsing from and to the wire `Digest`, and
//! hashing helpers. Shared by the coordinator's blob store, the worker's blob cache and the clients.

use sha2::{Digest as _, Sha256};

use crate::v1;

/// The name of a content-addressed blob: the sha256 of its bytes and their count.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct BlobDigest {
    /// The sha256 of the bytes.
    pub sha256: [u8; 32],
    /// Length of the blob in bytes.
    pub size_bytes: u64,
}

/// Why a wire digest is not a valid blob name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DigestError {
    /// The digest field was absent.
    #[error("digest is missing")]
    Missing,
    /// The hex string is not 64 lowercase or uppercase hexadecimal digits.
    #[error("digest {0:?} is not 64 hexadecimal digits")]
    BadHex(String),
}

impl BlobDigest {
    /// The digest of `data`.
    pub fn of(data: &[u8]) -> Self {
        Self {
            sha256: Sha256::digest(data).into(),
            size_bytes: data.len() as u64,
        }
    }

    /// Lowercase hexadecimal sha256.
    pub fn hex(&self) -> String {
        hex::encode(self.sha256)
    }

    /// Parses a wire digest.
    pub fn from_proto(d: &v1::Digest) -> Result<Self, DigestError> {
        let bytes =
            hex::decode(&d.sha256_hex).map_err(|_| DigestError::BadHex(d.sha256_hex.clone()))?;
        let sha256: [u8; 32] = bytes
            .try_into()
            .map_err(|_| DigestError::BadHex(d.sha256_hex.clone()))?;
        Ok(Self {
            sha256,
            size_bytes: d.size_bytes,
        })
    }

    /// Parses an optional wire digest, as prost represents message fields.
    pub fn from_proto_opt(d: Option<&v1::Digest>) -> Result<Self, DigestError> {
        Self::from_proto(d.ok_or(DigestError::Missing)?)
    }

    /// The wire form.
    pub fn to_proto(&self) -> v1::Digest {
        v1::Digest {
            sha256_hex: self.hex(),
            size_bytes: self.size_bytes,
        }
    }
}

impl std::fmt::Debug for BlobDigest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.hex(), self.size_bytes)
    }
}

impl std::fmt::Display for BlobDigest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.hex(), self.size_bytes)
    }
}

/// Splits `data` into chunks of at most [`crate::MAX_CHUNK_BYTES`]; an empty input yields one empty
/// chunk so that every stream carries at least one message.
pub fn chunks(data: &[u8]) -> impl Iterator<Item = &[u8]> {
    let empty: &[u8] = &[];
    let first = if data.is_empty() { Some(empty) } else { None };
    first.into_iter().chain(data.chunks(crate::MAX_CHUNK_BYTES))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn digest_round_trips_through_the_wire_form() {
        let d = BlobDigest::of(b"sylva");
        assert_eq!(BlobDigest::from_proto(&d.to_proto()), Ok(d));
        assert_eq!(d.size_bytes, 5);
    }

    #[test]
    fn malformed_hex_is_rejected() {
        let bad = v1::Digest {
            sha256_hex: "abc".into(),
            size_bytes: 1,
        };
        assert!(matches!(
            BlobDigest::from_proto(&bad),
            Err(DigestError::BadHex(_))
        ));
        assert_eq!(BlobDigest::from_proto_opt(None), Err(DigestError::Missing));
    }

    #[test]
    fn chunks_never_exceed_one_mebibyte() {
        let data = vec![7u8; crate::MAX_CHUNK_BYTES * 2 + 3];
        let sizes: Vec<_> = chunks(&data).map(<[u8]>::len).collect();
        assert_eq!(
            sizes,
            vec![crate::MAX_CHUNK_BYTES, crate::MAX_CHUNK_BYTES, 3]
        );
        assert_eq!(chunks(&[]).count(), 1);
    }
}
