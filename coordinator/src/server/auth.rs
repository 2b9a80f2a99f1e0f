//! Who may call what: the admin and worker bearer tokens, checked in constant time
//! (SHA-256 digests compared, so a token's prefix leaks nothing), and the rules that
//! refuse a token set which would let anyone in.

pub(super) use flywheel_core::token::{bearer, matches_any};
use tonic::Request;
use tonic::Status;

use super::Coordinator;

/// Who may call what.
#[derive(Debug, Clone, Default)]
pub struct Tokens {
    /// May lease, heartbeat, report and move artifacts, and read status and results.
    pub worker: Vec<String>,
    /// May also submit and cancel.
    pub admin: Vec<String>,
}

/// The shortest token a coordinator accepts, in bytes.
pub const MIN_TOKEN_BYTES: usize = 16;

impl Tokens {
    /// Refuses token sets that would let anyone in: no admin token, or a token that is
    /// empty, padded with whitespace or shorter than [`MIN_TOKEN_BYTES`] (an unset
    /// `$ADMIN` on a command line, a trailing comma in `FLYWHEEL_WORKER_TOKENS`).
    pub fn validate(&self) -> Result<(), String> {
        if self.admin.is_empty() {
            return Err("no admin token: give --admin-token or --admin-token-file".to_owned());
        }
        for (role, tokens) in [("admin", &self.admin), ("worker", &self.worker)] {
            for (i, token) in tokens.iter().enumerate() {
                let what = format!("{role} token {} of {}", i + 1, tokens.len());
                if token.trim().is_empty() {
                    return Err(format!("{what} is empty (an unset variable, or a stray comma?)"));
                }
                if token.trim() != token {
                    return Err(format!("{what} starts or ends with whitespace"));
                }
                if token.len() < MIN_TOKEN_BYTES {
                    return Err(format!(
                        "{what} is {} bytes: expected at least {MIN_TOKEN_BYTES} (e.g. `openssl rand -hex 16`)",
                        token.len()
                    ));
                }
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Role {
    Worker,
    Admin,
}

impl Coordinator {
    /// Whether `token` may read (an admin or a worker token).
    pub(super) fn may_read(&self, token: &str) -> bool {
        let tokens = &self.inner.config.tokens;
        matches_any(&tokens.admin, token) | matches_any(&tokens.worker, token)
    }

    /// Authorises `request` for `role` and unwraps its message.
    pub(super) fn admit<T>(&self, request: Request<T>, role: Role) -> Result<T, Status> {
        self.authorize(&request, role)?;
        Ok(request.into_inner())
    }

    /// [`Coordinator::admit`] for a call that changes the database: a read-only
    /// coordinator refuses it (after the token check).
    pub(super) fn admit_write<T>(&self, request: Request<T>, role: Role) -> Result<T, Status> {
        let message = self.admit(request, role)?;
        self.writable()?;
        Ok(message)
    }

    pub(super) fn authorize<T>(&self, request: &Request<T>, role: Role) -> Result<(), Status> {
        let header = request.metadata().get("authorization").and_then(|v| v.to_str().ok());
        let Some(token) = header.and_then(bearer) else {
            return Err(Status::unauthenticated("missing bearer token (authorization: Bearer <token>)"));
        };
        let tokens = &self.inner.config.tokens;
        let admin = matches_any(&tokens.admin, token);
        let worker = matches_any(&tokens.worker, token);
        match role {
            Role::Admin if admin => Ok(()),
            Role::Admin if worker => Err(Status::permission_denied("this call needs an admin token")),
            Role::Worker if admin || worker => Ok(()),
            _ => Err(Status::unauthenticated("unknown token")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tokens(admin: &[&str], worker: &[&str]) -> Tokens {
        let owned = |t: &[&str]| t.iter().map(|s| s.to_string()).collect();
        Tokens { admin: owned(admin), worker: owned(worker) }
    }

    /// An unset `$ADMIN`, a trailing comma, padding and short tokens are refused at
    /// start-up, each with what is wrong.
    #[test]
    fn weak_token_sets_are_refused() {
        let good = "0123456789abcdef";
        assert_eq!(tokens(&[good], &[good]).validate(), Ok(()));
        let err = |admin: &[&str], worker: &[&str]| tokens(admin, worker).validate().unwrap_err();
        assert_eq!(err(&[], &[good]), "no admin token: give --admin-token or --admin-token-file");
        assert_eq!(err(&[""], &[]), "admin token 1 of 1 is empty (an unset variable, or a stray comma?)");
        assert_eq!(
            err(&[good], &[good, " "]),
            "worker token 2 of 2 is empty (an unset variable, or a stray comma?)"
        );
        assert_eq!(err(&[&format!("{good} ")], &[]), "admin token 1 of 1 starts or ends with whitespace");
        assert_eq!(
            err(&[good], &["tok"]),
            "worker token 1 of 1 is 3 bytes: expected at least 16 (e.g. `openssl rand -hex 16`)"
        );
    }
}
