//! The worker's view of the coordinator's RPCs, as traits so that tests can intercept them:
//! [`BlobSource`] (BlobService.Read) and [`CoordinatorLink`] (WorkerService.Connect), with their
//! tonic implementations over a `Channel`.

use std::future::Future;
use std::pin::Pin;

use sylva_proto::auth::BearerToken;
use sylva_proto::digest::BlobDigest;
use sylva_proto::v1::{
    self, blob_service_client::BlobServiceClient, worker_service_client::WorkerServiceClient,
};
use sylva_proto::MAX_MESSAGE_BYTES;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::transport::Channel;

/// The coordinator's messages as a stream.
pub type Downlink =
    Pin<Box<dyn Stream<Item = Result<v1::CoordinatorMessage, tonic::Status>> + Send>>;

/// Why a blob could not be fetched.
#[derive(Debug, thiserror::Error)]
pub enum FetchError {
    /// The RPC failed.
    #[error("BlobService.Read {digest}: {status}")]
    Rpc {
        /// The blob.
        digest: BlobDigest,
        /// The status returned.
        status: tonic::Status,
    },
    /// The bytes did not hash to the digest.
    #[error("BlobService.Read {digest}: received bytes hash to {actual}")]
    WrongDigest {
        /// The blob asked for.
        digest: BlobDigest,
        /// What arrived.
        actual: BlobDigest,
    },
}

/// Reads blobs from the coordinator.
pub trait BlobSource: Send + Sync + 'static {
    /// The blob's bytes, verified against `digest`.
    fn read(&self, digest: BlobDigest) -> impl Future<Output = Result<Vec<u8>, FetchError>> + Send;
}

/// Opens worker streams to the coordinator.
pub trait CoordinatorLink: Send + Sync + 'static {
    /// Opens one `WorkerService.Connect` stream carrying `uplink`.
    fn connect(
        &self,
        uplink: mpsc::Receiver<v1::WorkerMessage>,
    ) -> impl Future<Output = Result<Downlink, tonic::Status>> + Send;
}

/// The tonic clients over one channel.
#[derive(Clone)]
pub struct GrpcCoordinator {
    channel: Channel,
    token: BearerToken,
}

impl GrpcCoordinator {
    /// Clients over an established (or lazily connecting) channel, without a token.
    pub fn new(channel: Channel) -> Self {
        Self::with_token(channel, BearerToken::none())
    }

    /// Clients over `channel` whose requests carry `token` (a `worker` or `admin` token).
    pub fn with_token(channel: Channel, token: BearerToken) -> Self {
        Self { channel, token }
    }
}

impl BlobSource for GrpcCoordinator {
    async fn read(&self, digest: BlobDigest) -> Result<Vec<u8>, FetchError> {
        let rpc = |status| FetchError::Rpc { digest, status };
        let mut client =
            BlobServiceClient::with_interceptor(self.channel.clone(), self.token.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES);
        let mut stream = client
            .read(v1::ReadRequest {
                digest: Some(digest.to_proto()),
            })
            .await
            .map_err(rpc)?
            .into_inner();
        let mut data = Vec::with_capacity(
            usize::try_from(digest.size_bytes)
                .unwrap_or(0)
                .min(64 << 20),
        );
        while let Some(chunk) = stream.message().await.map_err(rpc)? {
            data.extend_from_slice(&chunk.data);
            if data.len() as u64 > digest.size_bytes {
                break;
            }
        }
        let actual = BlobDigest::of(&data);
        if actual != digest {
            return Err(FetchError::WrongDigest { digest, actual });
        }
        Ok(data)
    }
}

impl CoordinatorLink for GrpcCoordinator {
    async fn connect(
        &self,
        uplink: mpsc::Receiver<v1::WorkerMessage>,
    ) -> Result<Downlink, tonic::Status> {
        let mut client =
            WorkerServiceClient::with_interceptor(self.channel.clone(), self.token.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let down = client
            .connect(ReceiverStream::new(uplink))
            .await?
            .into_inner();
        Ok(Box::pin(down))
    }
}
