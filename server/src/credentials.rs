//! Credentials, in no protocol's terms: random bearer tokens (stored as SHA-256), one-time
//! enrolment codes, Argon2id passwords checked in reused memory, and the login limits'
//! constants. `auth` builds the HTTP extractors on them; `admin` and the engines use them too.

use argon2::{Argon2, PasswordHasher};

use crate::hash::sha256_hex;

/// Prefix of a microscope's token.
pub const AGENT_TOKEN_PREFIX: &str = "bsm_";
/// Prefix of a user session token.
pub const USER_TOKEN_PREFIX: &str = "bsu_";
/// How long a user session lasts, ms.
pub const SESSION_MS: i64 = 12 * 3600 * 1000;
/// The cookie that carries a web session's token.
pub const SESSION_COOKIE: &str = "bloodscan_session";

/// Failed logins in a row after which an account is locked (NIST SP 800-63B §5.2.2 allows at
/// most 100), whatever addresses they came from.
pub const ACCOUNT_FAILURES: i64 = 100;
/// How long such a lock lasts, ms; each failure after it locks the account again.
pub const ACCOUNT_LOCK_MS: i64 = 15 * 60 * 1000;

/// A real Argon2id hash to verify against when the user is unknown, so a login's timing does
/// not reveal which user names exist.
pub static DUMMY_PHC: std::sync::LazyLock<String> =
    std::sync::LazyLock::new(|| hash_password("no such user").unwrap_or_default());

/// A new 256-bit bearer token with a recognisable prefix.
pub fn new_token(prefix: &str) -> String {
    let mut bytes = [0u8; 32];
    rand::fill(&mut bytes);
    format!("{prefix}{}", hex::encode(bytes))
}

/// A one-time enrolment code a technician can type: 20 characters of Crockford base32 (100 bits)
/// in groups of five.
pub fn new_enrolment_code() -> String {
    const ALPHABET: &[u8; 32] = b"0123456789ABCDEFGHJKMNPQRSTVWXYZ";
    let mut bytes = [0u8; 20];
    rand::fill(&mut bytes);
    let chars: Vec<char> = bytes
        .iter()
        .map(|b| char::from(ALPHABET[usize::from(b & 31)]))
        .collect();
    chars
        .chunks(5)
        .map(|group| group.iter().collect::<String>())
        .collect::<Vec<_>>()
        .join("-")
}

/// The stored form of an enrolment code: case and dashes do not matter when typed.
pub fn enrolment_code_sha256(code: &str) -> String {
    let normal: String = code
        .chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .map(|c| c.to_ascii_uppercase())
        .collect();
    sha256_hex(normal.as_bytes())
}

/// Argon2id with OWASP's minimum parameters (19 MiB, t = 2, p = 1), as a PHC string.
pub fn hash_password(password: &str) -> Result<String, HashError> {
    Argon2::default()
        .hash_password(password.as_bytes())
        .map(|hash| hash.to_string())
        .map_err(|e| HashError(e.to_string()))
}

/// Argon2 refused to hash (out of memory, a parameter out of range).
#[derive(Debug, thiserror::Error)]
#[error("hashing a password: {0}")]
pub struct HashError(String);

/// True when `password` matches the stored PHC string. Argon2's memory (19 MiB a check) comes
/// from a pool of blocks reused from check to check: allocated fresh each time, the allocator
/// kept every freed block resident (about 19 MiB more per check, never returned). At most as
/// many blocks exist as checks run at once, which the login limiter bounds.
pub fn verify_password(password: &str, phc: &str) -> bool {
    let mut memory = VERIFY_MEMORY
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .pop()
        .unwrap_or_default();
    let ok = verify_password_in(password, phc, &mut memory).is_some();
    VERIFY_MEMORY
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .push(memory);
    ok
}

/// Argon2 memory blocks of earlier checks, for the next (one per check running at once).
static VERIFY_MEMORY: std::sync::Mutex<Vec<Vec<argon2::Block>>> = std::sync::Mutex::new(Vec::new());

/// [`verify_password`] with `memory` as Argon2's working memory (grown as the hash needs);
/// Some when the password matches.
fn verify_password_in(password: &str, phc: &str, memory: &mut Vec<argon2::Block>) -> Option<()> {
    let hash = argon2::PasswordHash::new(phc).ok()?;
    let (salt, expected) = (hash.salt.as_ref()?, hash.hash.as_ref()?);
    let params = argon2::Params::try_from(&hash).ok()?;
    let algorithm = argon2::Algorithm::try_from(hash.algorithm.as_str()).ok()?;
    let version = match hash.version {
        Some(v) => argon2::Version::try_from(v).ok()?,
        None => argon2::Version::default(),
    };
    let blocks = params.block_count();
    if memory.len() < blocks {
        memory.resize(blocks, argon2::Block::new());
    }
    let mut out = vec![0u8; expected.len()];
    Argon2::new(algorithm, version, params)
        .hash_password_into_with_memory(password.as_bytes(), salt, &mut out, &mut memory[..blocks])
        .ok()?;
    // Output's comparison takes the same time whatever the bytes.
    (argon2::password_hash::phc::Output::new(&out).ok()? == *expected).then_some(())
}

/// Longest password checked, bytes: NIST SP 800-63B asks for at least 64 characters to be
/// allowed; past this a login is refused without hashing what was sent.
pub const MAX_PASSWORD_BYTES: usize = 1024;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passwords_are_checked_as_argon2_checks_them_in_reused_memory() {
        use argon2::PasswordVerifier;
        let phc = hash_password("giemsa stained smear").unwrap();
        for (password, right) in [
            ("giemsa stained smear", true),
            ("giemsa stained smeaR", false),
        ] {
            assert_eq!(verify_password(password, &phc), right, "{password}");
            let theirs = Argon2::default()
                .verify_password(
                    password.as_bytes(),
                    &argon2::PasswordHash::new(&phc).unwrap(),
                )
                .is_ok();
            assert_eq!(theirs, right);
        }
        assert!(!verify_password("x", "not a phc string"));
        // One check at a time leaves one block of memory, sized to the hash, however many.
        let mut memory = Vec::new();
        for _ in 0..3 {
            verify_password_in("x", &phc, &mut memory);
        }
        let params = argon2::Params::default();
        assert_eq!(memory.len(), params.block_count());
        let pool = VERIFY_MEMORY
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .len();
        assert!(pool <= 2, "{pool} blocks pooled by sequential checks");
    }
}
