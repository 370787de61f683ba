//! Bearer-token check for the learner's RPCs.
//!
//! A shared secret is enough for a training cluster: it keeps stray or
//! misconfigured clients (another run's actors, a port scan) from pushing
//! trajectories or pulling weights. It is only as private as the channel, so
//! use it with TLS across untrusted networks. The check knows nothing about
//! gRPC; `service` turns a failure into a `Status`.

use tonic::metadata::MetadataMap;

/// Metadata key carrying the token (`authorization: Bearer <token>`).
pub const AUTHORIZATION: &str = "authorization";

/// Why a request is not authenticated (deliberately vague towards the peer).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    /// No `authorization` metadata, or not of the form `Bearer <token>`.
    #[error("missing bearer token")]
    Missing,
    /// A bearer token that is not the run's.
    #[error("invalid bearer token")]
    Invalid,
}

/// The token every request must present, or none (auth off).
#[derive(Clone, Debug)]
pub struct BearerAuth {
    token: Option<Vec<u8>>,
}

impl BearerAuth {
    /// Checks for `token` when it is `Some`; accepts everything otherwise.
    pub fn new(token: Option<&str>) -> BearerAuth {
        BearerAuth {
            token: token.map(|t| t.as_bytes().to_vec()),
        }
    }

    /// Whether the request metadata carries the expected token.
    pub fn check(&self, metadata: &MetadataMap) -> Result<(), AuthError> {
        let Some(expected) = &self.token else {
            return Ok(());
        };
        let presented = metadata
            .get(AUTHORIZATION)
            .and_then(|value| value.to_str().ok())
            .and_then(|value| value.strip_prefix("Bearer "))
            .ok_or(AuthError::Missing)?;
        if constant_time_eq(presented.trim().as_bytes(), expected) {
            Ok(())
        } else {
            Err(AuthError::Invalid)
        }
    }
}

/// Compares without an early exit, so the time taken does not tell an
/// attacker how many leading bytes were right.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metadata(value: Option<&str>) -> MetadataMap {
        let mut map = MetadataMap::new();
        if let Some(v) = value {
            map.insert(AUTHORIZATION, v.parse().expect("ascii metadata"));
        }
        map
    }

    #[test]
    fn only_the_right_bearer_token_passes() {
        let auth = BearerAuth::new(Some("s3cret"));
        assert_eq!(auth.check(&metadata(Some("Bearer s3cret"))), Ok(()));
        assert_eq!(auth.check(&metadata(None)), Err(AuthError::Missing));
        assert_eq!(
            auth.check(&metadata(Some("s3cret"))),
            Err(AuthError::Missing)
        );
        assert_eq!(
            auth.check(&metadata(Some("Bearer s3cres"))),
            Err(AuthError::Invalid)
        );
        assert_eq!(
            auth.check(&metadata(Some("Bearer s3cret-and-more"))),
            Err(AuthError::Invalid)
        );
    }

    #[test]
    fn without_a_token_everything_passes() {
        assert_eq!(BearerAuth::new(None).check(&metadata(None)), Ok(()));
    }
}
