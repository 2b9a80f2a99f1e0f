//! Artifacts on the wire: content hashes, and bundles that carry a directory of files
//! (a policy) as one blob.
//!
//! A bundle is `FWB1`, the file count (u32 LE), then per file its name length (u32
//! LE), name (UTF-8, a plain file name), length (u64 LE) and bytes, in name order, so
//! the same files always give the same bundle and hash.

use sha2::{Digest, Sha256};

const MAGIC: &[u8; 4] = b"FWB1";

/// Hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// Whether `text` looks like a hex SHA-256.
pub fn is_hash(text: &str) -> bool {
    text.len() == 64 && text.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

/// The first 12 characters of a hash or experiment id, as people see it (all of a
/// shorter one).
pub fn short(id: &str) -> &str {
    id.get(..12).unwrap_or(id)
}

/// Why bytes are not a bundle.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BundleError {
    NotABundle,
    Truncated,
    BadName(String),
}

impl std::fmt::Display for BundleError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BundleError::NotABundle => write!(f, "not a flywheel bundle (no FWB1 header)"),
            BundleError::Truncated => write!(f, "bundle is truncated"),
            BundleError::BadName(n) => write!(f, "bundle file name {n:?} is not a plain file name"),
        }
    }
}

impl std::error::Error for BundleError {}

fn check_name(name: &str) -> Result<(), BundleError> {
    let plain = !name.is_empty() && name != "." && name != ".." && !name.contains(['/', '\\', '\0']);
    if plain { Ok(()) } else { Err(BundleError::BadName(name.to_owned())) }
}

/// Packs files (name, bytes); names must be plain file names.
pub fn pack(files: &[(String, Vec<u8>)]) -> Result<Vec<u8>, BundleError> {
    let mut sorted: Vec<&(String, Vec<u8>)> = files.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(&b.0));
    let mut out = MAGIC.to_vec();
    out.extend((sorted.len() as u32).to_le_bytes());
    for (name, bytes) in sorted {
        check_name(name)?;
        out.extend((name.len() as u32).to_le_bytes());
        out.extend(name.as_bytes());
        out.extend((bytes.len() as u64).to_le_bytes());
        out.extend(bytes);
    }
    Ok(out)
}

/// Unpacks a bundle into (name, bytes) in name order.
pub fn unpack(bytes: &[u8]) -> Result<Vec<(String, Vec<u8>)>, BundleError> {
    let rest = bytes.strip_prefix(MAGIC.as_slice()).ok_or(BundleError::NotABundle)?;
    let mut cursor = rest;
    let mut take = |n: usize| -> Result<&[u8], BundleError> {
        if cursor.len() < n {
            return Err(BundleError::Truncated);
        }
        let (head, tail) = cursor.split_at(n);
        cursor = tail;
        Ok(head)
    };
    let count = u32::from_le_bytes(take(4)?.try_into().expect("4 bytes"));
    let mut files = Vec::new();
    for _ in 0..count {
        let len = u32::from_le_bytes(take(4)?.try_into().expect("4 bytes")) as usize;
        let name =
            String::from_utf8(take(len)?.to_vec()).map_err(|_| BundleError::BadName("<not UTF-8>".into()))?;
        check_name(&name)?;
        let size = u64::from_le_bytes(take(8)?.try_into().expect("8 bytes")) as usize;
        files.push((name, take(size)?.to_vec()));
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_ids_are_their_first_twelve_characters() {
        let id = sha256_hex(b"abc");
        assert_eq!(short(&id), "ba7816bf8f01");
        assert_eq!(short("abc"), "abc");
    }

    #[test]
    fn sha256_of_abc() {
        assert_eq!(sha256_hex(b"abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
        assert!(is_hash(&sha256_hex(b"")));
        assert!(!is_hash("ABC"));
    }

    #[test]
    fn round_trip_in_name_order_whatever_the_input_order() {
        let a = vec![("policy.pt".to_owned(), vec![1, 2, 3]), ("policy.json".to_owned(), b"{}".to_vec())];
        let b: Vec<_> = a.iter().rev().cloned().collect();
        let (pa, pb) = (pack(&a).unwrap(), pack(&b).unwrap());
        assert_eq!(pa, pb);
        let files = unpack(&pa).unwrap();
        assert_eq!(files[0].0, "policy.json");
        assert_eq!(files[1], ("policy.pt".to_owned(), vec![1, 2, 3]));
    }

    #[test]
    fn damaged_bundles_and_paths_are_refused() {
        let bundle = pack(&[("x".to_owned(), vec![0; 10])]).unwrap();
        assert_eq!(unpack(&bundle[..bundle.len() - 1]), Err(BundleError::Truncated));
        assert_eq!(unpack(b"nope"), Err(BundleError::NotABundle));
        assert_eq!(pack(&[("../etc".to_owned(), vec![])]), Err(BundleError::BadName("../etc".into())));
    }
}
