//! Validated identifiers: robot cell ids and operator ids (`[A-Za-z0-9_-]+`, bounded length).
//!
//! Ids become key-expression chunks, so a bad id could widen a subscription (`*`, `**`, `/`) or
//! reach the admin space (`@`); this module is the only place they are checked.

use std::fmt;

use serde::{Deserialize, Serialize};

/// Longest id accepted, in bytes.
pub const MAX_ID_LEN: usize = 64;

/// Why a string is not a valid id.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum IdError {
    /// The id is empty.
    #[error("id is empty")]
    Empty,
    /// The id is longer than [`MAX_ID_LEN`] bytes.
    #[error("id is {len} bytes long, the limit is {max}")]
    TooLong {
        /// Length of the offending id in bytes.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// The id holds a character outside `[A-Za-z0-9_-]`.
    #[error("id holds {ch:?} at byte {index}; only A-Z a-z 0-9 _ - are allowed")]
    BadChar {
        /// The offending character.
        ch: char,
        /// Its byte index.
        index: usize,
    },
}

/// Checks `s` against `[A-Za-z0-9_-]{1,MAX_ID_LEN}`.
pub fn check_id(s: &str) -> Result<(), IdError> {
    if s.is_empty() {
        return Err(IdError::Empty);
    }
    if s.len() > MAX_ID_LEN {
        return Err(IdError::TooLong {
            len: s.len(),
            max: MAX_ID_LEN,
        });
    }
    match s
        .char_indices()
        .find(|(_, c)| !(c.is_ascii_alphanumeric() || *c == '_' || *c == '-'))
    {
        Some((index, ch)) => Err(IdError::BadChar { ch, index }),
        None => Ok(()),
    }
}

macro_rules! id_type {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
        #[serde(try_from = "String", into = "String")]
        pub struct $name(String);

        impl $name {
            /// Validates and wraps `s`.
            pub fn new(s: impl Into<String>) -> Result<Self, IdError> {
                let s = s.into();
                check_id(&s)?;
                Ok(Self(s))
            }
            /// The id as a string slice.
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl TryFrom<String> for $name {
            type Error = IdError;
            fn try_from(s: String) -> Result<Self, IdError> {
                Self::new(s)
            }
        }

        impl std::str::FromStr for $name {
            type Err = IdError;
            fn from_str(s: &str) -> Result<Self, IdError> {
                Self::new(s)
            }
        }

        impl From<$name> for String {
            fn from(id: $name) -> String {
                id.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }

        impl AsRef<str> for $name {
            fn as_ref(&self) -> &str {
                &self.0
            }
        }
    };
}

id_type!(
    /// A robot cell id (`{cell}` in the key expressions; default `cell1`).
    CellId
);
id_type!(
    /// An operator id (`{op}` in the key expressions).
    OperatorId
);

impl Default for CellId {
    fn default() -> Self {
        Self("cell1".to_owned())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_pattern() {
        assert!(OperatorId::new("alice_01-B").is_ok());
        assert_eq!(CellId::default().as_str(), "cell1");
    }

    #[test]
    fn rejects_each_way() {
        assert_eq!(OperatorId::new(""), Err(IdError::Empty));
        assert_eq!(
            OperatorId::new("a".repeat(65)),
            Err(IdError::TooLong { len: 65, max: 64 })
        );
        assert!(OperatorId::new("a".repeat(64)).is_ok());
        for bad in ["a/b", "*", "**", "@x", "a b", "é", "a;b", "a$b"] {
            assert!(
                matches!(OperatorId::new(bad), Err(IdError::BadChar { .. })),
                "{bad}"
            );
        }
    }

    #[test]
    fn serde_validates() {
        let ok: OperatorId = serde_json::from_str("\"bob\"").unwrap();
        assert_eq!(ok.as_str(), "bob");
        assert!(serde_json::from_str::<OperatorId>("\"b/b\"").is_err());
        assert_eq!(serde_json::to_string(&ok).unwrap(), "\"bob\"");
    }
}
