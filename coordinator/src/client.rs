//! Clients of the coordinator's `RenderService` and `BlobService`, used by `sylva submit`,
//! `sylva status`, the embedded `sylva render` and the tests. Each RPC client sits behind a trait
//! ([`RenderApi`], [`BlobApi`]) so a test can intercept it; the helpers ([`read_scene_blobs`],
//! [`upload_missing`], [`watch_until_done`], [`fetch_output`], [`fetch_output_to`]) are written
//! against the traits.

use std::future::Future;
use std::path::Path;

use sylva_core::scene::{Scene, SpeciesDef};
use sylva_proto::auth::{BearerToken, Credentials};
use sylva_proto::digest::{chunks, BlobDigest};
use sylva_proto::v1::{
    self, blob_service_client::BlobServiceClient, render_service_client::RenderServiceClient,
};
use sylva_proto::MAX_MESSAGE_BYTES;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

/// A channel whose every request carries the client's bearer token (if it has one).
pub type TokenChannel = InterceptedService<Channel, BearerToken>;

/// Why a client operation failed, with context.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// An RPC returned an error status.
    #[error("{call}: {} ({:?})", status.message(), status.code())]
    Rpc {
        /// Which call.
        call: &'static str,
        /// The status.
        status: tonic::Status,
    },
    /// A local file could not be read.
    #[error("{path}: {message}")]
    Local {
        /// The file.
        path: String,
        /// What failed.
        message: String,
    },
    /// The server answered something that does not fit the protocol.
    #[error("{0}")]
    Protocol(String),
}

fn rpc(call: &'static str) -> impl FnOnce(tonic::Status) -> ClientError {
    move |status| ClientError::Rpc { call, status }
}

/// A stream of server messages.
pub type ServerStream<T> = tonic::Streaming<T>;

/// The calls of `RenderService`.
pub trait RenderApi: Send {
    /// `SubmitJob`.
    fn submit_job(
        &mut self,
        req: v1::SubmitJobRequest,
    ) -> impl Future<Output = Result<v1::SubmitJobResponse, tonic::Status>> + Send;
    /// `GetJob`.
    fn get_job(
        &mut self,
        job_id: &str,
    ) -> impl Future<Output = Result<v1::JobStatus, tonic::Status>> + Send;
    /// `ListJobs`.
    fn list_jobs(
        &mut self,
    ) -> impl Future<Output = Result<v1::ListJobsResponse, tonic::Status>> + Send;
    /// `CancelJob`.
    fn cancel_job(
        &mut self,
        job_id: &str,
    ) -> impl Future<Output = Result<v1::JobStatus, tonic::Status>> + Send;
    /// `WatchJob`.
    fn watch_job(
        &mut self,
        job_id: &str,
        include_tiles: bool,
    ) -> impl Future<Output = Result<ServerStream<v1::JobEvent>, tonic::Status>> + Send;
    /// `FetchResult` of a job's first (or only) frame.
    fn fetch_result(
        &mut self,
        job_id: &str,
        format: &str,
    ) -> impl Future<Output = Result<ServerStream<v1::FetchResultResponse>, tonic::Status>> + Send;
    /// `FetchResult` of frame `frame` (0-based) of a sequence job.
    fn fetch_frame_result(
        &mut self,
        job_id: &str,
        format: &str,
        frame: u32,
    ) -> impl Future<Output = Result<ServerStream<v1::FetchResultResponse>, tonic::Status>> + Send;
}

/// The calls of `BlobService` that clients make.
pub trait BlobApi: Send {
    /// `FindMissing`.
    fn find_missing(
        &mut self,
        digests: Vec<v1::Digest>,
    ) -> impl Future<Output = Result<Vec<v1::Digest>, tonic::Status>> + Send;
    /// `Write` of one whole blob.
    fn write(
        &mut self,
        digest: BlobDigest,
        data: Vec<u8>,
    ) -> impl Future<Output = Result<(), tonic::Status>> + Send;
}

/// Both services over one channel.
#[derive(Clone)]
pub struct GrpcClient {
    render: RenderServiceClient<TokenChannel>,
    blobs: BlobServiceClient<TokenChannel>,
}

impl GrpcClient {
    /// Clients over `channel`, without a token.
    pub fn new(channel: Channel) -> Self {
        Self::with_token(channel, BearerToken::none())
    }

    /// Clients over `channel` whose requests carry `token`.
    pub fn with_token(channel: Channel, token: BearerToken) -> Self {
        Self {
            render: RenderServiceClient::with_interceptor(channel.clone(), token.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
            blobs: BlobServiceClient::with_interceptor(channel, token)
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        }
    }

    /// Connects to a coordinator URL such as `http://127.0.0.1:7400`, without a token.
    pub async fn connect(url: &str) -> Result<Self, ClientError> {
        Self::connect_with(url, &Credentials::none()).await
    }

    /// Connects to a coordinator URL (`https://` with TLS); every request carries the token.
    pub async fn connect_with(url: &str, credentials: &Credentials) -> Result<Self, ClientError> {
        let token = credentials.token.clone();
        let endpoint = credentials
            .tls
            .endpoint(url)
            .map_err(|e| ClientError::Protocol(e.to_string()))?;
        let channel = endpoint.connect().await.map_err(|e| {
            ClientError::Protocol(format!("cannot connect to the coordinator at {url}: {e}"))
        })?;
        Ok(Self::with_token(channel, token))
    }
}

impl RenderApi for GrpcClient {
    async fn submit_job(
        &mut self,
        req: v1::SubmitJobRequest,
    ) -> Result<v1::SubmitJobResponse, tonic::Status> {
        Ok(self.render.submit_job(req).await?.into_inner())
    }
    async fn get_job(&mut self, job_id: &str) -> Result<v1::JobStatus, tonic::Status> {
        Ok(self
            .render
            .get_job(v1::GetJobRequest {
                job_id: job_id.into(),
            })
            .await?
            .into_inner())
    }
    async fn list_jobs(&mut self) -> Result<v1::ListJobsResponse, tonic::Status> {
        Ok(self
            .render
            .list_jobs(v1::ListJobsRequest {})
            .await?
            .into_inner())
    }
    async fn cancel_job(&mut self, job_id: &str) -> Result<v1::JobStatus, tonic::Status> {
        Ok(self
            .render
            .cancel_job(v1::CancelJobRequest {
                job_id: job_id.into(),
            })
            .await?
            .into_inner())
    }
    async fn watch_job(
        &mut self,
        job_id: &str,
        include_tiles: bool,
    ) -> Result<ServerStream<v1::JobEvent>, tonic::Status> {
        Ok(self
            .render
            .watch_job(v1::WatchJobRequest {
                job_id: job_id.into(),
                include_tiles,
            })
            .await?
            .into_inner())
    }
    async fn fetch_result(
        &mut self,
        job_id: &str,
        format: &str,
    ) -> Result<ServerStream<v1::FetchResultResponse>, tonic::Status> {
        self.fetch_frame_result(job_id, format, 0).await
    }
    async fn fetch_frame_result(
        &mut self,
        job_id: &str,
        format: &str,
        frame: u32,
    ) -> Result<ServerStream<v1::FetchResultResponse>, tonic::Status> {
        Ok(self
            .render
            .fetch_result(v1::FetchResultRequest {
                job_id: job_id.into(),
                format: format.into(),
                frame,
            })
            .await?
            .into_inner())
    }
}

impl BlobApi for GrpcClient {
    async fn find_missing(
        &mut self,
        digests: Vec<v1::Digest>,
    ) -> Result<Vec<v1::Digest>, tonic::Status> {
        Ok(self
            .blobs
            .find_missing(v1::FindMissingRequest { digests })
            .await?
            .into_inner()
            .missing)
    }
    async fn write(&mut self, digest: BlobDigest, data: Vec<u8>) -> Result<(), tonic::Status> {
        let mut messages = Vec::new();
        for (i, c) in chunks(&data).enumerate() {
            messages.push(v1::WriteRequest {
                digest: (i == 0).then(|| digest.to_proto()),
                data: c.to_vec(),
            });
        }
        self.blobs.write(tokio_stream::iter(messages)).await?;
        Ok(())
    }
}

/// A scene read from disk as blobs: the TOML text and the mesh files it names.
pub struct SceneBlobs {
    /// The scene text's digest.
    pub scene: BlobDigest,
    /// `(path as written in the scene, digest)` of each mesh file.
    pub assets: Vec<(String, BlobDigest)>,
    /// Every blob's bytes, scene first.
    pub blobs: Vec<(BlobDigest, Vec<u8>)>,
}

/// Reads a scene file and the mesh files it refers to, validating the scene first.
pub fn read_scene_blobs(path: &Path) -> Result<SceneBlobs, ClientError> {
    let local = |p: &Path, message: String| ClientError::Local {
        path: p.display().to_string(),
        message,
    };
    let text = std::fs::read(path).map_err(|e| local(path, format!("cannot read: {e}")))?;
    let as_str = std::str::from_utf8(&text).map_err(|e| local(path, format!("not UTF-8: {e}")))?;
    let scene = Scene::from_toml_str(as_str).map_err(|e| local(path, e.to_string()))?;
    let base = path.parent().unwrap_or_else(|| Path::new("."));
    let scene_digest = BlobDigest::of(&text);
    let mut blobs = vec![(scene_digest, text)];
    let mut assets = Vec::new();
    for s in &scene.species {
        if let Some(mesh) = s.file() {
            let data = species_file_bytes(s, &base.join(mesh))?;
            let d = BlobDigest::of(&data);
            assets.push((mesh.to_string_lossy().into_owned(), d));
            blobs.push((d, data));
        }
    }
    Ok(SceneBlobs {
        scene: scene_digest,
        assets,
        blobs,
    })
}

/// A scene already in memory (mesh paths resolved, as [`Scene::load`] leaves them) as blobs: its
/// TOML serialisation and the mesh files it names.
pub fn scene_blobs_from_scene(scene: &Scene) -> Result<SceneBlobs, ClientError> {
    let text = scene.to_toml_string().into_bytes();
    let scene_digest = BlobDigest::of(&text);
    let mut blobs = vec![(scene_digest, text)];
    let mut assets = Vec::new();
    for s in &scene.species {
        if let Some(mesh) = s.file() {
            let data = species_file_bytes(s, mesh)?;
            let d = BlobDigest::of(&data);
            assets.push((mesh.to_string_lossy().into_owned(), d));
            blobs.push((d, data));
        }
    }
    Ok(SceneBlobs {
        scene: scene_digest,
        assets,
        blobs,
    })
}

/// The bytes a species' geometry file is shipped as: an OBJ file as it is; a glTF file with
/// the external buffers and images it names embedded as `data:` URIs, so that the species is
/// one self-contained asset that workers read without any other file.
fn species_file_bytes(s: &SpeciesDef, file: &Path) -> Result<Vec<u8>, ClientError> {
    let local = |message: String| ClientError::Local {
        path: file.display().to_string(),
        message,
    };
    let kind = if s.gltf.is_some() {
        "glTF file"
    } else {
        "mesh"
    };
    let data =
        std::fs::read(file).map_err(|e| local(format!("{kind} of species {:?}: {e}", s.name)))?;
    if s.gltf.is_none() {
        return Ok(data);
    }
    sylva_core::species::gltf::embed_external_files(&data, file)
        .map_err(|e| local(format!("glTF file of species {:?}: {e}", s.name)))
}

/// Uploads the blobs the coordinator lacks; returns how many bytes were sent.
pub async fn upload_missing<B: BlobApi>(
    client: &mut B,
    blobs: &SceneBlobs,
) -> Result<u64, ClientError> {
    let digests: Vec<v1::Digest> = blobs.blobs.iter().map(|(d, _)| d.to_proto()).collect();
    let missing = client
        .find_missing(digests)
        .await
        .map_err(rpc("BlobService.FindMissing"))?;
    let mut sent = 0;
    for m in missing {
        let d = BlobDigest::from_proto(&m)
            .map_err(|e| ClientError::Protocol(format!("FindMissing returned {e}")))?;
        if let Some((_, data)) = blobs.blobs.iter().find(|(x, _)| *x == d) {
            client
                .write(d, data.clone())
                .await
                .map_err(rpc("BlobService.Write"))?;
            sent += d.size_bytes;
        }
    }
    Ok(sent)
}

/// The submission for uploaded scene blobs, with the default render options.
pub fn submit_request(blobs: &SceneBlobs, name: &str) -> v1::SubmitJobRequest {
    submit_request_with(blobs, name, None)
}

/// The submission for uploaded scene blobs with render `options` (for example
/// `v1::RenderOptions { progressive: true }`); `None`: the defaults.
pub fn submit_request_with(
    blobs: &SceneBlobs,
    name: &str,
    options: Option<v1::RenderOptions>,
) -> v1::SubmitJobRequest {
    v1::SubmitJobRequest {
        scene: Some(blobs.scene.to_proto()),
        assets: blobs
            .assets
            .iter()
            .map(|(path, d)| v1::Asset {
                path: path.clone(),
                digest: Some(d.to_proto()),
            })
            .collect(),
        name: name.to_string(),
        options,
    }
}

/// Follows a job until it ends, calling `on_event` for every event; returns the final status.
pub async fn watch_until_done<R: RenderApi>(
    client: &mut R,
    job_id: &str,
    include_tiles: bool,
    mut on_event: impl FnMut(&v1::JobEvent) + Send,
) -> Result<v1::JobStatus, ClientError> {
    let mut stream = client
        .watch_job(job_id, include_tiles)
        .await
        .map_err(rpc("RenderService.WatchJob"))?;
    while let Some(event) = stream
        .message()
        .await
        .map_err(rpc("RenderService.WatchJob"))?
    {
        on_event(&event);
        if let Some(v1::job_event::Event::Finished(status)) = event.event {
            return Ok(status);
        }
    }
    Err(ClientError::Protocol(format!(
        "the watch stream of {job_id} ended before the job did"
    )))
}

/// Downloads one output of a finished job (`format` is `exr` or `png`) into memory, verifying
/// its sha256; [`fetch_output_to`] streams it to a writer instead.
pub async fn fetch_output<R: RenderApi>(
    client: &mut R,
    job_id: &str,
    format: &str,
) -> Result<Vec<u8>, ClientError> {
    let mut data = Vec::new();
    fetch_output_to(client, job_id, format, &mut data).await?;
    Ok(data)
}

/// Downloads one output of a finished job (`format` is `exr` or `png`) chunk by chunk into
/// `out`, hashing as it goes; returns its digest once it verified against the header (on an
/// error, what was written to `out` is not the output). Memory stays one chunk whatever the
/// output's size.
pub async fn fetch_output_to<R: RenderApi>(
    client: &mut R,
    job_id: &str,
    format: &str,
    out: &mut (impl std::io::Write + Send),
) -> Result<BlobDigest, ClientError> {
    fetch_frame_output_to(client, job_id, format, 0, out).await
}

/// Downloads one output of frame `frame` (0-based) of a finished job into memory, verifying its
/// sha256 (frame 0 of a single-frame job is its only frame).
pub async fn fetch_frame_output<R: RenderApi>(
    client: &mut R,
    job_id: &str,
    format: &str,
    frame: u32,
) -> Result<Vec<u8>, ClientError> {
    let mut data = Vec::new();
    fetch_frame_output_to(client, job_id, format, frame, &mut data).await?;
    Ok(data)
}

/// [`fetch_output_to`] of frame `frame` (0-based) of a sequence job.
pub async fn fetch_frame_output_to<R: RenderApi>(
    client: &mut R,
    job_id: &str,
    format: &str,
    frame: u32,
    out: &mut (impl std::io::Write + Send),
) -> Result<BlobDigest, ClientError> {
    use sha2::Digest as _;
    let mut stream = client
        .fetch_frame_result(job_id, format, frame)
        .await
        .map_err(rpc("RenderService.FetchResult"))?;
    let mut header = None;
    let mut hasher = sha2::Sha256::new();
    let mut size_bytes = 0u64;
    while let Some(m) = stream
        .message()
        .await
        .map_err(rpc("RenderService.FetchResult"))?
    {
        match m.part {
            Some(v1::fetch_result_response::Part::Header(h)) => header = Some(h),
            Some(v1::fetch_result_response::Part::Data(d)) => {
                hasher.update(&d);
                size_bytes += d.len() as u64;
                out.write_all(&d).map_err(|e| ClientError::Local {
                    path: format!("the {format} output of {job_id}"),
                    message: format!("cannot write: {e}"),
                })?;
            }
            None => {}
        }
    }
    let header =
        header.ok_or_else(|| ClientError::Protocol("FetchResult sent no header".into()))?;
    let actual = BlobDigest {
        sha256: hasher.finalize().into(),
        size_bytes,
    };
    if actual.hex() != header.sha256_hex || actual.size_bytes != header.size_bytes {
        return Err(ClientError::Protocol(format!(
            "{} arrived corrupt: {} bytes hashing to {}, expected {} bytes hashing to {}",
            header.name,
            actual.size_bytes,
            actual.hex(),
            header.size_bytes,
            header.sha256_hex
        )));
    }
    Ok(actual)
}
