//! Bearer tokens, compared in constant time: SHA-256 digests are compared, so neither a
//! token's prefix nor its length leaks through timing. The coordinator and the policy
//! server check their callers with these.

use crate::bundle::sha256_hex;

/// Whether `token` is one of `tokens`, in time that depends on neither which one nor
/// any token's length: SHA-256 digests (64 hex digits each) are compared, every one of them,
/// without stopping at the first difference.
pub fn matches_any(tokens: &[String], token: &str) -> bool {
    let given = sha256_hex(token.as_bytes());
    tokens.iter().fold(false, |found, t| {
        let want = sha256_hex(t.as_bytes());
        found | (want.bytes().zip(given.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0)
    })
}

/// The token of an `authorization` value, `Bearer TOKEN`.
pub fn bearer(value: &str) -> Option<&str> {
    value.strip_prefix("Bearer ")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Equal tokens match; a prefix, an extension, the empty token and an empty set do not.
    #[test]
    fn only_equal_tokens_match() {
        let set = vec!["0123456789abcdef".to_owned(), "fedcba9876543210".to_owned()];
        assert!(matches_any(&set, "fedcba9876543210"));
        assert!(!matches_any(&set, "fedcba987654321"));
        assert!(!matches_any(&set, "fedcba98765432100"));
        assert!(!matches_any(&set, ""));
        assert!(!matches_any(&[], "0123456789abcdef"));
        assert_eq!(bearer("Bearer abc"), Some("abc"));
        assert_eq!(bearer("bearer abc"), None);
    }
}
