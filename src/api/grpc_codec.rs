//! The gRPC codec: prost, behind a check that a message's structure will not cost more memory than its bytes.
//!
//! prost makes a heap object of every length-delimited field it decodes (a `String`, a `Vec`, a nested message
//! of a few hundred bytes), so a message of empty 2-byte fields (`inputs`, `outputs`, parameter map entries)
//! decodes into 70 to 300 times its size: one 256 MiB message would need tens of GiB. Counting those fields
//! first, over the raw bytes, bounds that to [`MAX_LENGTH_DELIMITED`] objects whatever the message claims.
//! Scalars are not counted: each costs at most 8 heap bytes for at least 2 on the wire.
//!
//! Undecodable messages are the caller's fault: INVALID_ARGUMENT (prost's own codec answers INTERNAL).

use std::marker::PhantomData;

use prost::Message;
use tonic::Status;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic_prost::ProstEncoder;

/// Length-delimited fields one message may hold, nested ones included. A request needs a few dozen.
pub const MAX_LENGTH_DELIMITED: usize = 4096;

/// How deep nested messages are looked into. The protos here nest four levels; fields deeper than that are
/// unknown to prost, which skips them without allocating.
const MAX_DEPTH: usize = 8;

/// Decode `bytes` as `U` unless its length-delimited fields are more than [`MAX_LENGTH_DELIMITED`].
pub fn decode_bounded<U: Message + Default>(bytes: impl prost::bytes::Buf) -> Result<U, Status> {
    let fields = length_delimited_fields(bytes.chunk(), 0).unwrap_or(0);
    if fields > MAX_LENGTH_DELIMITED {
        return Err(Status::invalid_argument(format!(
            "the message holds more than {MAX_LENGTH_DELIMITED} strings, byte fields and nested messages"
        )));
    }
    U::decode(bytes).map_err(|e| Status::invalid_argument(format!("undecodable message: {e}")))
}

/// The length-delimited fields of `bytes` read as a protobuf message, with those of every field that itself
/// reads as a message, stopping once past the limit; `None` when `bytes` is not a message.
fn length_delimited_fields(mut bytes: &[u8], depth: usize) -> Option<usize> {
    let mut count = 0usize;
    while !bytes.is_empty() {
        let key = varint(&mut bytes)?;
        if key >> 3 == 0 {
            return None;
        }
        match key & 7 {
            0 => {
                varint(&mut bytes)?;
            }
            1 => bytes = bytes.get(8..)?,
            5 => bytes = bytes.get(4..)?,
            2 => {
                let len = usize::try_from(varint(&mut bytes)?).ok()?;
                let payload = bytes.get(..len)?;
                bytes = &bytes[len..];
                count += 1;
                if depth < MAX_DEPTH {
                    // A string or raw bytes usually does not parse as a message; when it happens to, its count
                    // is small next to its size.
                    count += length_delimited_fields(payload, depth + 1).unwrap_or(0);
                }
            }
            // Groups (long deprecated) and invalid wire types: not a message this check understands.
            _ => return None,
        }
        if count > MAX_LENGTH_DELIMITED {
            return Some(count);
        }
    }
    Some(count)
}

fn varint(bytes: &mut &[u8]) -> Option<u64> {
    let mut value = 0u64;
    for shift in (0..70).step_by(7) {
        let (&b, rest) = bytes.split_first()?;
        *bytes = rest;
        value |= u64::from(b & 0x7f).checked_shl(shift).unwrap_or(0);
        if b & 0x80 == 0 {
            return Some(value);
        }
    }
    None
}

/// [`tonic_prost::ProstCodec`] with [`decode_bounded`] as its decoder; build.rs names it for every service.
#[derive(Debug, Clone)]
pub struct BoundedProstCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for BoundedProstCodec<T, U> {
    fn default() -> Self {
        Self(PhantomData)
    }
}

impl<T, U> Codec for BoundedProstCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = BoundedDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstEncoder::new(BufferSettings::default())
    }

    fn decoder(&mut self) -> Self::Decoder {
        BoundedDecoder(PhantomData)
    }
}

#[derive(Debug)]
pub struct BoundedDecoder<U>(PhantomData<U>);

impl<U: Message + Default> Decoder for BoundedDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        decode_bounded(buf).map(Some)
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::proto::inference as pb;

    #[test]
    fn ordinary_requests_pass_and_decode() {
        let request = pb::ModelInferRequest {
            model_name: "pca".into(),
            inputs: vec![pb::model_infer_request::InferInputTensor {
                name: "points".into(),
                datatype: "FP32".into(),
                shape: vec![2, 3],
                ..Default::default()
            }],
            raw_input_contents: vec![vec![0u8; 24]],
            ..Default::default()
        };
        let bytes = request.encode_to_vec();
        assert!(length_delimited_fields(&bytes, 0).unwrap() < 16);
        assert_eq!(decode_bounded::<pb::ModelInferRequest>(bytes.as_slice()).unwrap(), request);
    }

    #[test]
    fn many_empty_fields_are_refused_before_decoding() {
        // Field 5 (`inputs`) with an empty message, again and again: 2 bytes each on the wire.
        let bytes: Vec<u8> = [0x2a, 0x00].repeat(MAX_LENGTH_DELIMITED + 1);
        let e = decode_bounded::<pb::ModelInferRequest>(bytes.as_slice()).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e}");
        // Nested: one input holding many parameter map entries.
        let nested: Vec<u8> = [0x22, 0x00].repeat(MAX_LENGTH_DELIMITED + 1);
        let mut bytes = vec![0x2a];
        prost::encoding::encode_varint(nested.len() as u64, &mut bytes);
        bytes.extend_from_slice(&nested);
        assert!(decode_bounded::<pb::ModelInferRequest>(bytes.as_slice()).is_err());
    }

    #[test]
    fn undecodable_bytes_are_invalid_argument() {
        let e = decode_bounded::<pb::ModelInferRequest>(&[0x0a, 0xff, 0xff, 0xff, 0xff, 0x0f][..]).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
    }
}
