//! The wire codec: prost's, except that a request that is not a valid protobuf message is
//! `INVALID_ARGUMENT` (the client sent bad bytes) rather than tonic's `INTERNAL`, which would
//! read as a fault of the server. Encoding is prost's unchanged.
use std::marker::PhantomData;

use prost::Message;
use tonic::codec::{Codec, DecodeBuf, Decoder};
use tonic::Status;
use tonic_prost::ProstCodec;

/// [`ProstCodec`] with decode errors as `INVALID_ARGUMENT`; named by the generated services
/// (`build.rs`, `codec_path`).
#[derive(Debug, Clone)]
pub struct ArgumentCodec<T, U>(ProstCodec<T, U>);

impl<T, U> Default for ArgumentCodec<T, U> {
    fn default() -> Self {
        Self(ProstCodec::default())
    }
}

impl<T, U> Codec for ArgumentCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = <ProstCodec<T, U> as Codec>::Encoder;
    type Decoder = ArgumentDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        self.0.encoder()
    }

    fn decoder(&mut self) -> Self::Decoder {
        ArgumentDecoder(PhantomData)
    }
}

/// Decodes one message, a failure as `INVALID_ARGUMENT`.
#[derive(Debug)]
pub struct ArgumentDecoder<U>(PhantomData<U>);

impl<U: Message + Default> Decoder for ArgumentDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        U::decode(buf).map(Some).map_err(|e| Status::invalid_argument(format!("the message is not valid protobuf for {}: {e}", std::any::type_name::<U>().rsplit("::").next().unwrap_or("it"))))
    }
}
