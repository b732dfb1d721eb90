//! Access control: bearer tokens (`--auth-token-file`), one per client, each client with its own
//! share of the sessions.
//!
//! The token file has one client per line, `NAME TOKEN` (or a bare `TOKEN`, then named
//! `client-<line>`); blank lines and lines starting with `#` are skipped. Tokens are at least
//! [`MIN_TOKEN_LEN`] characters, printable ASCII without spaces, and unique, as are the names.
//! Every call must carry the gRPC metadata `authorization: Bearer <TOKEN>`; anything else is
//! answered UNAUTHENTICATED before the request is decoded. The server keeps only the SHA-256
//! digests of the tokens and looks a presented token up by its digest, so the comparison's
//! timing does not depend on how much of a secret a guess shares.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use tonic::{Request, Status};

/// The shortest token accepted: 16 characters (a 96-bit random token in base64).
pub const MIN_TOKEN_LEN: usize = 16;

/// Who made a call: the client's name from the token file, or [`Client::anonymous`] when the
/// server runs without tokens. The interceptor puts it into each request's extensions.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Client(pub String);

impl Client {
    /// The one client of a server without `--auth-token-file`.
    pub fn anonymous() -> Self {
        Self(String::new())
    }
}

/// What is wrong with a token file.
#[derive(Debug, thiserror::Error)]
pub enum TokenFileError {
    #[error("{path}: cannot read the token file")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}:{line}: {msg}")]
    Line { path: PathBuf, line: usize, msg: String },
    #[error("{path}: no tokens (one `NAME TOKEN` per line)")]
    Empty { path: PathBuf },
}

/// The clients allowed in, by the digest of their token.
#[derive(Debug, Clone)]
pub struct Tokens {
    by_digest: HashMap<[u8; 32], Client>,
}

fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

impl Tokens {
    /// Reads a token file (format in the module header).
    pub fn read(path: &Path) -> Result<Self, TokenFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| TokenFileError::Io { path: path.to_path_buf(), source })?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            if let Ok(m) = std::fs::metadata(path) {
                if m.permissions().mode() & 0o077 != 0 {
                    tracing::warn!("{}: the token file is readable by other users (chmod 600 it)", path.display());
                }
            }
        }
        Self::parse(&text, path)
    }

    /// Parses a token file's text; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, TokenFileError> {
        let mut by_digest = HashMap::new();
        let mut names = std::collections::HashSet::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let bad = |msg: String| TokenFileError::Line { path: path.to_path_buf(), line: i + 1, msg };
            let fields: Vec<&str> = line.split_whitespace().collect();
            let (name, token) = match fields.as_slice() {
                [token] => (format!("client-{}", i + 1), *token),
                [name, token] => (name.to_string(), *token),
                _ => return Err(bad("expected `NAME TOKEN` or `TOKEN`".into())),
            };
            if token.len() < MIN_TOKEN_LEN {
                return Err(bad(format!("the token of `{name}` has {} characters; at least {MIN_TOKEN_LEN}", token.len())));
            }
            if !token.bytes().all(|b| b.is_ascii_graphic()) {
                return Err(bad(format!("the token of `{name}` must be printable ASCII")));
            }
            if !names.insert(name.clone()) {
                return Err(bad(format!("client `{name}` is named twice")));
            }
            if by_digest.insert(digest(token), Client(name.clone())).is_some() {
                return Err(bad(format!("the token of `{name}` is another client's too")));
            }
        }
        if by_digest.is_empty() {
            return Err(TokenFileError::Empty { path: path.to_path_buf() });
        }
        Ok(Self { by_digest })
    }

    /// How many clients.
    pub fn len(&self) -> usize {
        self.by_digest.len()
    }

    /// Whether there are none (never, once read).
    pub fn is_empty(&self) -> bool {
        self.by_digest.is_empty()
    }

    /// The client whose `authorization` metadata this request carries.
    pub fn client_of<T>(&self, req: &Request<T>) -> Result<Client, Status> {
        let header = req.metadata().get("authorization").ok_or_else(|| Status::unauthenticated("authorization: missing; send `authorization: Bearer <token>`"))?;
        let value = header.to_str().map_err(|_| Status::unauthenticated("authorization: not ASCII"))?;
        let token = value.strip_prefix("Bearer ").ok_or_else(|| Status::unauthenticated("authorization: expected `Bearer <token>`"))?;
        self.by_digest.get(&digest(token.trim())).cloned().ok_or_else(|| Status::unauthenticated("authorization: unknown token"))
    }
}

/// The interceptor in front of the service: with tokens, the caller must present one; the
/// client (or [`Client::anonymous`]) goes into the request's extensions for the service.
#[derive(Debug, Clone)]
pub struct Gate(pub Option<std::sync::Arc<Tokens>>);

impl tonic::service::Interceptor for Gate {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        let client = match &self.0 {
            Some(tokens) => tokens.client_of(&req)?,
            None => Client::anonymous(),
        };
        req.extensions_mut().insert(client);
        Ok(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Tokens, TokenFileError> {
        Tokens::parse(text, Path::new("tokens"))
    }

    fn request(auth: Option<&str>) -> Request<()> {
        let mut r = Request::new(());
        if let Some(a) = auth {
            r.metadata_mut().insert("authorization", a.parse().unwrap());
        }
        r
    }

    #[test]
    fn tokens_admit_their_clients_and_nobody_else() {
        let t = parse("# robots\narm 0123456789abcdef0\n\nfedcba98765432100\n").unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t.client_of(&request(Some("Bearer 0123456789abcdef0"))).unwrap(), Client("arm".into()));
        assert_eq!(t.client_of(&request(Some("Bearer fedcba98765432100"))).unwrap(), Client("client-4".into()));
        for bad in [None, Some("Bearer 0123456789abcdef"), Some("0123456789abcdef0"), Some("Basic 0123456789abcdef0")] {
            let e = t.client_of(&request(bad)).unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{bad:?}");
        }
    }

    #[test]
    fn bad_token_files_are_refused_naming_the_line() {
        for (text, want) in [
            ("arm short\n", "tokens:1: the token of `arm` has 5 characters"),
            ("arm 0123456789abcdef0\narm 0123456789abcdef1\n", "tokens:2: client `arm` is named twice"),
            ("a 0123456789abcdef0\nb 0123456789abcdef0\n", "tokens:2: the token of `b` is another client's too"),
            ("a b c\n", "tokens:1: expected"),
            ("# nothing\n\n", "tokens: no tokens"),
        ] {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.starts_with(want), "{text:?}: {e}");
        }
    }
}
