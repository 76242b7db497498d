//! Binary file framing for models and checkpoints, and crash-safe writes.
//!
//! Layout (little endian):
//! ```text
//! magic    [u8; 8]   b"MDNPRIOR"
//! kind     [u8; 8]   what the payload is, e.g. b"mdnprior", b"ckpt\0\0\0\0"
//! version  u32       the payload's format version
//! length   u64       payload length in bytes
//! crc32    u32       CRC-32 of the payload
//! payload  [u8]      bincode 2 (serde, standard config)
//! ```
//! A truncated, corrupted (any flipped byte), foreign or wrong-version file is refused with an
//! error naming the file and what is wrong. Writes go to a temporary file in the same folder,
//! are synced, then renamed over the target, so a crash never leaves half a file.

use anyhow::{bail, Context, Result};
use serde::{de::DeserializeOwned, Serialize};
use std::io::Write;
use std::path::Path;

pub const MAGIC: [u8; 8] = *b"MDNPRIOR";
const HEADER_LEN: usize = 8 + 8 + 4 + 8 + 4;

/// FNV-1a, 64 bit: a stable hash (std's hasher is randomised per process).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

fn kind_tag(kind: &str) -> [u8; 8] {
    let mut tag = [0u8; 8];
    let bytes = kind.as_bytes();
    tag[..bytes.len().min(8)].copy_from_slice(&bytes[..bytes.len().min(8)]);
    tag
}

/// Standard bincode, with a size limit so a crafted length prefix cannot ask for a huge allocation.
fn bincode_config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<{ 1 << 32 }>()
}

/// Encode `value` into a framed byte buffer.
pub fn encode<T: Serialize>(kind: &str, version: u32, value: &T) -> Result<Vec<u8>> {
    let payload =
        bincode::serde::encode_to_vec(value, bincode_config()).context("encoding payload")?;
    Ok(frame(kind, version, &payload))
}

/// `payload` behind the header (magic, kind, version, length, CRC).
fn frame(kind: &str, version: u32, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_LEN + payload.len());
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&kind_tag(kind));
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(payload).to_le_bytes());
    out.extend_from_slice(payload);
    out
}

/// What the decoders' fuzz tests share (checkpoint.rs, prior_model.rs).
/// Writes this process's pid to `path`, if given: the "ready file" every fleet component
/// writes once it can do its work (`scripts/fleet.sh` waits for it).
pub fn write_ready_file(path: Option<&std::path::Path>) -> anyhow::Result<()> {
    use anyhow::Context;
    if let Some(p) = path {
        std::fs::write(p, std::process::id().to_string())
            .with_context(|| format!("writing ready file {}", p.display()))?;
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod fuzz {
    use proptest::prelude::*;

    /// Arbitrary bytes, byte flips (position, xor mask) and a cut position.
    pub fn mutations() -> impl Strategy<Value = (Vec<u8>, Vec<(usize, u8)>, usize)> {
        let junk = proptest::collection::vec(any::<u8>(), 0..300);
        let flips = proptest::collection::vec((any::<usize>(), 1u8..=255), 1..6);
        (junk, flips, any::<usize>())
    }

    /// `bytes` with every flip applied (positions wrap around).
    pub fn flipped(bytes: &[u8], flips: &[(usize, u8)]) -> Vec<u8> {
        let mut out = bytes.to_vec();
        for (i, x) in flips {
            let n = out.len();
            out[i % n] ^= x;
        }
        out
    }

    /// `payload` behind a valid header and CRC, so that a decoder gets past the checksum and
    /// must cope with the payload itself.
    pub fn reframe(kind: &str, version: u32, payload: &[u8]) -> Vec<u8> {
        super::frame(kind, version, payload)
    }
}

/// The format version of a framed buffer of `kind` (None when it is not one).
pub fn format_version(bytes: &[u8], kind: &str) -> Option<u32> {
    if bytes.len() < HEADER_LEN || bytes[..8] != MAGIC || bytes[8..16] != kind_tag(kind) {
        return None;
    }
    Some(u32::from_le_bytes(bytes[16..20].try_into().ok()?))
}

/// Decode a framed buffer; `what` names the source in errors (usually the path).
pub fn decode<T: DeserializeOwned>(
    bytes: &[u8],
    kind: &str,
    version: u32,
    what: &str,
) -> Result<T> {
    if bytes.len() < HEADER_LEN || bytes[..8] != MAGIC {
        bail!(
            "{what} is not an mdn-priors file (no magic tag); give a file written by this project"
        );
    }
    let tag = &bytes[8..16];
    if tag != kind_tag(kind) {
        let found = String::from_utf8_lossy(tag)
            .trim_end_matches('\0')
            .to_string();
        bail!("{what} holds a {found:?} payload, expected {kind:?}");
    }
    let found_version = u32::from_le_bytes(bytes[16..20].try_into().unwrap());
    if found_version != version {
        bail!("{what} has format version {found_version}, this build reads version {version}; re-create it with this build");
    }
    let length = u64::from_le_bytes(bytes[20..28].try_into().unwrap());
    let crc = u32::from_le_bytes(bytes[28..32].try_into().unwrap());
    let payload = &bytes[HEADER_LEN..];
    if (payload.len() as u64) < length {
        bail!(
            "{what} is truncated: {} of {length} payload bytes present",
            payload.len()
        );
    }
    if (payload.len() as u64) > length {
        bail!(
            "{what} has {} trailing bytes after its payload: corrupted",
            payload.len() as u64 - length
        );
    }
    if crc32fast::hash(payload) != crc {
        bail!("{what} is corrupted: payload checksum mismatch");
    }
    let (value, used) = bincode::serde::decode_from_slice(payload, bincode_config())
        .map_err(|e| anyhow::anyhow!("{what} does not decode: {e}"))?;
    if used != payload.len() {
        bail!("{what} is corrupted: payload has unread bytes");
    }
    Ok(value)
}

/// Write bytes crash-consistently: temp file in the same folder, fsync, rename, fsync folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("creating folder {}", dir.display()))?;
    let file_name = path
        .file_name()
        .with_context(|| format!("{} has no file name", path.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        file_name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| -> Result<()> {
        let mut f =
            std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(bytes)
            .with_context(|| format!("writing {}", tmp.display()))?;
        f.sync_all()
            .with_context(|| format!("syncing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display()))?;
        if let Ok(d) = std::fs::File::open(&dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Frame and write `value` crash-consistently.
pub fn save<T: Serialize>(path: &Path, kind: &str, version: u32, value: &T) -> Result<()> {
    let bytes = encode(kind, version, value)?;
    write_atomic(path, &bytes)
}

/// Read and decode a framed file; errors name the file.
pub fn load<T: DeserializeOwned>(path: &Path, kind: &str, version: u32) -> Result<T> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    decode(&bytes, kind, version, &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[derive(serde::Serialize, serde::Deserialize, PartialEq, Debug)]
    struct Thing {
        name: String,
        values: Vec<f32>,
    }

    fn thing() -> Thing {
        Thing {
            name: "x".into(),
            values: vec![1.0, 2.5, -3.0],
        }
    }

    #[test]
    fn round_trip_through_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.bin");
        save(&path, "thing", 3, &thing()).unwrap();
        let back: Thing = load(&path, "thing", 3).unwrap();
        assert_eq!(back, thing());
        // No temporary file is left behind.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn refuses_truncated_flipped_foreign_and_wrong_version() {
        let bytes = encode("thing", 3, &thing()).unwrap();
        let err = |b: &[u8], kind: &str, v: u32| {
            format!("{:#}", decode::<Thing>(b, kind, v, "f.bin").unwrap_err())
        };
        assert!(err(&bytes[..bytes.len() - 2], "thing", 3).contains("truncated"));
        assert!(err(&bytes[..10], "thing", 3).contains("not an mdn-priors file"));
        for i in HEADER_LEN..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x10;
            assert!(err(&b, "thing", 3).contains("corrupted"), "byte {i}");
        }
        assert!(err(b"hello world, this is not a model file", "thing", 3)
            .contains("not an mdn-priors file"));
        assert!(err(&bytes, "other", 3).contains("expected \"other\""));
        assert!(err(&bytes, "thing", 4).contains("version 3"));
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = decode::<Thing>(&bytes, "thing", 3, "fuzz");
            let mut framed = encode("thing", 3, &thing()).unwrap();
            framed.truncate(HEADER_LEN);
            framed.extend_from_slice(&bytes);
            let _ = decode::<Thing>(&framed, "thing", 3, "fuzz");
        }
    }
}
