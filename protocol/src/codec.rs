//! The one JSON codec of the wire: [`encode`] and a bounded, strict [`decode`].
//!
//! `decode` refuses payloads above [`MAX_PAYLOAD_BYTES`] before parsing and rejects trailing
//! bytes; it never panics on any input. It does not validate meaning: see [`decode_valid`].

use serde::{Serialize, de::DeserializeOwned};

use crate::validate::{InboundError, Valid, Validate};

/// Largest payload any receiver parses (docs/CONTRACT.md §5).
pub const MAX_PAYLOAD_BYTES: usize = 64 * 1024;

/// Why bytes are not a message.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CodecError {
    /// The payload exceeds [`MAX_PAYLOAD_BYTES`].
    #[error("payload is {len} bytes, the limit is {max}")]
    TooLarge {
        /// Payload length.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// Not JSON of the expected shape.
    #[error("bad JSON: {0}")]
    Json(#[from] serde_json::Error),
}

/// Encodes a message as compact JSON.
pub fn encode<T: Serialize>(msg: &T) -> Result<Vec<u8>, CodecError> {
    Ok(serde_json::to_vec(msg)?)
}

/// Decodes JSON bytes into `T`, refusing oversize payloads and trailing bytes.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, CodecError> {
    if bytes.len() > MAX_PAYLOAD_BYTES {
        return Err(CodecError::TooLarge {
            len: bytes.len(),
            max: MAX_PAYLOAD_BYTES,
        });
    }
    Ok(serde_json::from_slice(bytes)?)
}

/// Decodes and validates: the receivers' one entry point for inbound messages.
pub fn decode_valid<T: DeserializeOwned + Validate>(
    bytes: &[u8],
) -> Result<Valid<T>, InboundError> {
    let msg: T = decode(bytes)?;
    Ok(msg.validate()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::*;

    #[test]
    fn oversize_refused_before_parsing() {
        let big = vec![b' '; MAX_PAYLOAD_BYTES + 1];
        assert!(matches!(
            decode::<EStop>(&big),
            Err(CodecError::TooLarge { len, .. }) if len == MAX_PAYLOAD_BYTES + 1
        ));
    }

    #[test]
    fn trailing_bytes_refused() {
        let s = br#"{"source":"a","reason":"r","t_ns":1} x"#;
        assert!(matches!(decode::<EStop>(s), Err(CodecError::Json(_))));
    }

    #[test]
    fn bad_json_is_an_error() {
        assert!(decode::<DeltaCommand>(b"{").is_err());
        assert!(decode::<DeltaCommand>(b"").is_err());
        assert!(decode::<DeltaCommand>(br#"{"op":1}"#).is_err());
    }
}
