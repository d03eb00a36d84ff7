//! sylva-tests: the end-to-end harness. [`Farm`] starts a coordinator on `127.0.0.1:0` and any
//! number of in-process workers (a [`LocalFarm`], each worker with its own blob cache and scene
//! cache, as separate processes would have), talks to them through the real gRPC clients, and
//! can kill a worker by aborting its task. [`reference_render`] renders a scene directly, without the farm, for
//! comparisons; [`tiny_tree_scene`] is a small scene that keeps the suite fast on two cores;
//! [`backend::TestBackend`] wraps a real backend with delays, batches, failures and counters;
//! [`certs::TestCa`] makes the TLS tests' certificates; [`http`] is the dashboard tests' HTTP
//! client and [`browser::Browser`] drives headless Chromium for its browser test.

pub mod backend;
pub mod browser;
pub mod certs;
pub mod http;
pub mod tokens;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context as _;
use sylva_coordinator::client::{self, GrpcClient};
use sylva_coordinator::CoordinatorConfig;
use sylva_core::output::Framebuffer;
use sylva_core::render::{render_tile, PreparedScene};
use sylva_core::scene::Scene;
use sylva_core::tile::split_frame;
use sylva_proto::auth::Credentials;
use sylva_proto::v1;
use sylva_worker::backend::cpu::CpuBackend;
use sylva_worker::backend::Backend;
use sylva_worker::local_farm::{link_with, scene_cache_in, LocalFarm, LocalWorker};
use sylva_worker::runner::WorkerConfig;
use sylva_worker::scenes::SceneCache;

/// A coordinator and its workers on loopback: a [`LocalFarm`] with a scratch folder, the
/// workers' caches in it, and the gRPC helpers the tests use.
pub struct Farm {
    /// `http://127.0.0.1:PORT`.
    pub url: String,
    /// The coordinator's address.
    pub addr: SocketAddr,
    local: LocalFarm,
    dir: tempfile::TempDir,
}

impl Farm {
    /// Starts a coordinator with `config` on an ephemeral port.
    pub async fn start(config: CoordinatorConfig) -> anyhow::Result<Farm> {
        Self::start_with(config, Credentials::none()).await
    }

    /// [`Self::start`] for a coordinator with tokens or TLS: [`Self::add_worker_with`] workers and
    /// the connection checks use `credentials`.
    pub async fn start_with(
        config: CoordinatorConfig,
        credentials: Credentials,
    ) -> anyhow::Result<Farm> {
        let local = LocalFarm::start_with(config, credentials).await?;
        Self::around(local)
    }

    /// [`Self::start_with`], with the coordinator's web dashboard on its own loopback port
    /// ([`Self::dashboard_addr`]).
    pub async fn start_with_dashboard(
        config: CoordinatorConfig,
        credentials: Credentials,
    ) -> anyhow::Result<Farm> {
        let local = LocalFarm::start_with_dashboard(config, credentials).await?;
        Self::around(local)
    }

    /// Where the web dashboard listens (farms from [`Self::start_with_dashboard`]).
    pub fn dashboard_addr(&self) -> Option<SocketAddr> {
        self.local.dashboard_addr()
    }

    fn around(local: LocalFarm) -> anyhow::Result<Farm> {
        Ok(Farm {
            url: local.url(),
            addr: local.addr(),
            local,
            dir: tempfile::tempdir()?,
        })
    }

    /// The worker started `index`-th.
    pub fn worker(&mut self, index: usize) -> &mut LocalWorker {
        &mut self.local.workers[index]
    }

    /// Adds a CPU worker with `threads` render threads; returns its index.
    pub async fn add_cpu_worker(&mut self, threads: usize) -> anyhow::Result<usize> {
        let backend: Arc<dyn Backend> = Arc::new(CpuBackend::new(Some(threads))?);
        self.add_worker_with(backend).await
    }

    /// The index, configuration and caches (its own folder) of the next worker.
    fn next_worker(&self) -> anyhow::Result<(usize, WorkerConfig, Arc<SceneCache>)> {
        let index = self.local.workers.len();
        let scenes = scene_cache_in(&self.dir.path().join(format!("worker-{index}")), 1 << 30, 4)?;
        let config = WorkerConfig {
            name: format!("test-worker-{index}"),
            ..WorkerConfig::default()
        };
        Ok((index, config, scenes))
    }

    /// Adds a worker over any backend (its own blob and scene caches, as a separate process
    /// would have) and waits until it is connected; returns its index.
    pub async fn add_worker_with(&mut self, backend: Arc<dyn Backend>) -> anyhow::Result<usize> {
        let (index, config, scenes) = self.next_worker()?;
        self.local.add_worker(config, backend, scenes);
        let live = self.local.workers.iter().filter(|w| w.is_running()).count();
        self.wait_for_connected(live).await?;
        Ok(index)
    }

    /// Starts a worker over `backend` that connects with `credentials` (token, TLS), without
    /// waiting for it to connect (the coordinator may refuse it); returns its index.
    pub fn spawn_worker_with(
        &mut self,
        backend: Arc<dyn Backend>,
        credentials: &Credentials,
    ) -> anyhow::Result<usize> {
        let (index, mut config, scenes) = self.next_worker()?;
        config.max_connect_attempts = Some(3);
        let link = link_with(&self.url, credentials)?;
        self.local
            .workers
            .push(LocalWorker::spawn(link, config, backend, scenes));
        Ok(index)
    }

    /// A client of the coordinator that connects with `credentials` (token, TLS).
    pub async fn client_with(&self, credentials: &Credentials) -> anyhow::Result<GrpcClient> {
        Ok(GrpcClient::connect_with(&self.url, credentials).await?)
    }

    /// Number of workers connected to the coordinator now.
    pub async fn connected(&self) -> anyhow::Result<usize> {
        Ok(self.local.connected().await?)
    }

    /// Waits (up to 30 s) until at least `n` workers are connected.
    pub async fn wait_for_connected(&self, n: usize) -> anyhow::Result<()> {
        Ok(self
            .local
            .wait_for_connected(n, std::time::Duration::from_secs(30))
            .await?)
    }

    /// A client of the coordinator, with the farm's credentials.
    pub async fn client(&self) -> anyhow::Result<GrpcClient> {
        Ok(GrpcClient::connect_with(&self.url, self.local.credentials()).await?)
    }

    /// Uploads and submits the scene file at `path`; returns the job id.
    pub async fn submit(&self, path: &Path) -> anyhow::Result<String> {
        let mut c = self.client().await?;
        let blobs = client::read_scene_blobs(path)?;
        client::upload_missing(&mut c, &blobs).await?;
        let resp = sylva_coordinator::client::RenderApi::submit_job(
            &mut c,
            client::submit_request(&blobs, "test"),
        )
        .await
        .context("SubmitJob")?;
        Ok(resp.job_id)
    }

    /// Submits, waits, and fetches both outputs: `(final status, exr bytes, png bytes)`.
    pub async fn render(&self, path: &Path) -> anyhow::Result<(v1::JobStatus, Vec<u8>, Vec<u8>)> {
        let job = self.submit(path).await?;
        let mut c = self.client().await?;
        let status = client::watch_until_done(&mut c, &job, false, |_| {}).await?;
        anyhow::ensure!(
            status.state == v1::JobState::Succeeded as i32,
            "job ended in state {} with error {:?}",
            status.state,
            status.error
        );
        let exr = client::fetch_output(&mut c, &job, "exr").await?;
        let png = client::fetch_output(&mut c, &job, "png").await?;
        Ok((status, exr, png))
    }

    /// Stops the coordinator (workers keep running and start reconnecting), then starts a fresh
    /// one with `config` on the same port.
    pub async fn restart_coordinator(&mut self, config: CoordinatorConfig) -> anyhow::Result<()> {
        Ok(self.local.restart_coordinator(config).await?)
    }

    /// Kills the workers, stops the coordinator and waits for it.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        Ok(self.local.abort().await?)
    }

    /// A scratch folder that lives as long as the farm.
    pub fn scratch(&self) -> PathBuf {
        self.dir.path().to_path_buf()
    }
}

/// How long one step of a farm test may take before it counts as hung.
pub const STEP_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(180);

/// Awaits `f`, panicking with "test step timed out" after [`STEP_TIMEOUT`], so that a hung farm
/// fails its test instead of stalling the suite.
pub async fn within<T>(f: impl std::future::Future<Output = T>) -> T {
    tokio::time::timeout(STEP_TIMEOUT, f)
        .await
        .expect("test step timed out")
}

/// Reads a server stream until it ends with an error status, and returns that status; panics
/// if the stream ends cleanly (a refusal must say why).
pub async fn stream_error<T>(stream: &mut tonic::Streaming<T>) -> tonic::Status {
    loop {
        match stream.message().await {
            Ok(Some(_)) => continue,
            Ok(None) => panic!("stream closed without a status"),
            Err(e) => break e,
        }
    }
}

/// Renders a scene file directly (no farm): prepare, every tile, then the same encoders the
/// coordinator uses. Returns `(exr bytes, png bytes)`.
pub fn reference_render(path: &Path) -> anyhow::Result<(Vec<u8>, Vec<u8>)> {
    let scene = Scene::load(path)?;
    let models = scene
        .species
        .iter()
        .map(sylva_core::species::load)
        .collect::<Result<Vec<_>, _>>()?;
    let mut prepared = PreparedScene::from_models(&scene, models)?;
    prepared.light_species(None, &|_, _| {})?;
    let mut fb = Framebuffer::new(scene.camera.width, scene.camera.height);
    for tile in split_frame(
        scene.camera.width,
        scene.camera.height,
        scene.render.tile_size,
    ) {
        fb.insert(&render_tile(&prepared, tile))?;
    }
    let exr = fb.encode_exr(prepared.indirect.layer_name())?;
    let png = fb.encode_png(scene.render.exposure_ev, scene.render.tone_mapper)?;
    Ok((exr, png))
}

/// A tiny tree as OBJ text: a square trunk and a crown of leaf quads.
pub const TINY_TREE_OBJ: &str = "\
# a tiny test tree: trunk prism and four leaf quads
v -0.2 -0.2 0
v 0.2 -0.2 0
v 0.2 0.2 0
v -0.2 0.2 0
v -0.2 -0.2 3
v 0.2 -0.2 3
v 0.2 0.2 3
v -0.2 0.2 3
v -1.5 0 2.5
v 1.5 0 2.5
v 1.5 0 5
v -1.5 0 5
v 0 -1.5 2.5
v 0 1.5 2.5
v 0 1.5 5
v 0 -1.5 5
usemtl bark
f 1 2 6 5
f 2 3 7 6
f 3 4 8 7
f 4 1 5 8
usemtl leaf
f 9 10 11 12
f 13 14 15 16
";

/// Writes a small scene (three instances of [`TINY_TREE_OBJ`], `width × height` pixels, tiles of
/// `tile_size`, ambient lighting so that no lattice-Boltzmann solve slows the suite) and its mesh
/// into `dir`; returns the scene file's path.
pub fn tiny_tree_scene(
    dir: &Path,
    width: u32,
    height: u32,
    tile_size: u32,
    samples: u32,
) -> anyhow::Result<PathBuf> {
    tiny_tree_scene_lit(
        dir,
        width,
        height,
        tile_size,
        samples,
        "model = \"ambient\"",
    )
}

/// [`tiny_tree_scene`] lit by lattice-Boltzmann on an `n³` lattice.
pub fn tiny_tree_scene_lb(
    dir: &Path,
    width: u32,
    height: u32,
    tile_size: u32,
    n: u32,
) -> anyhow::Result<PathBuf> {
    tiny_tree_scene_lit(
        dir,
        width,
        height,
        tile_size,
        1,
        &format!("model = \"lb\"\nlattice_size = {n}"),
    )
}

fn tiny_tree_scene_lit(
    dir: &Path,
    width: u32,
    height: u32,
    tile_size: u32,
    samples: u32,
    lighting: &str,
) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("tiny_tree.obj"), TINY_TREE_OBJ)?;
    let scene = format!(
        r#"
[[species]]
name = "tiny"
mesh = "tiny_tree.obj"

[[instances]]
species = "tiny"
position = [0.0, 0.0, 0.0]

[[instances]]
species = "tiny"
position = [3.0, 2.0, 0.0]
rotation_deg = 40.0
scale = 1.3

[[instances]]
species = "tiny"
position = [-3.0, 4.0, 0.0]
rotation_deg = 110.0

[camera]
position = [0.0, -14.0, 3.0]
look_at = [0.0, 0.0, 2.5]
width = {width}
height = {height}

[render]
tile_size = {tile_size}
samples_per_pixel = {samples}

[lighting]
{lighting}
"#
    );
    let path = dir.join("scene.toml");
    std::fs::write(&path, scene)?;
    Ok(path)
}

/// A worker driven by hand over the worker protocol, for tests of workers that misbehave: it says
/// hello and grants credits, then does only what the test tells it (take assignments, answer
/// them with chosen bytes, or fall silent).
pub struct HandWorker {
    up: tokio::sync::mpsc::Sender<v1::WorkerMessage>,
    down: tonic::Streaming<v1::CoordinatorMessage>,
}

impl HandWorker {
    /// Connects to the coordinator at `url` as `name` and grants `credits`.
    pub async fn connect(url: &str, name: &str, credits: u32) -> anyhow::Result<HandWorker> {
        use sylva_proto::v1::worker_service_client::WorkerServiceClient;
        let channel = tonic::transport::Endpoint::from_shared(url.to_string())?
            .connect()
            .await?;
        let (up, rx) = tokio::sync::mpsc::channel(64);
        let hello = v1::worker_message::Kind::Hello(v1::Hello {
            name: name.into(),
            capabilities: None,
            protocol_version: sylva_proto::PROTOCOL_VERSION,
            worker_key: String::new(),
        });
        up.send(v1::WorkerMessage { kind: Some(hello) }).await?;
        let down = WorkerServiceClient::new(channel)
            .connect(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await?
            .into_inner();
        let w = HandWorker { up, down };
        w.grant(credits).await?;
        Ok(w)
    }

    /// Sends one message up the stream.
    pub async fn send(&self, kind: v1::worker_message::Kind) -> anyhow::Result<()> {
        self.up
            .send(v1::WorkerMessage { kind: Some(kind) })
            .await
            .map_err(|_| anyhow::anyhow!("the hand worker's uplink is closed"))
    }

    /// Grants `tasks` more credits.
    pub async fn grant(&self, tasks: u32) -> anyhow::Result<()> {
        self.send(v1::worker_message::Kind::Credit(v1::Credit { tasks }))
            .await
    }

    /// The next assignment, skipping other messages.
    pub async fn next_assignment(&mut self) -> anyhow::Result<v1::Assignment> {
        loop {
            match self.down.message().await?.map(|m| m.kind) {
                Some(Some(v1::coordinator_message::Kind::Assignment(a))) => return Ok(a),
                Some(_) => continue,
                None => anyhow::bail!("the coordinator closed the stream"),
            }
        }
    }

    /// Answers task `task_id` with `bytes`, in chunks as a worker would.
    pub async fn answer(&self, task_id: u64, bytes: &[u8]) -> anyhow::Result<()> {
        let mut offset_bytes = 0;
        for c in sylva_proto::digest::chunks(bytes) {
            let chunk = v1::ResultChunk {
                task_id,
                offset_bytes,
                data: c.to_vec(),
                total_size_bytes: bytes.len() as u64,
            };
            offset_bytes += c.len() as u64;
            self.send(v1::worker_message::Kind::Result(chunk)).await?;
        }
        Ok(())
    }

    /// Reads the stream to its end: the status it ended with, or `None` if it closed cleanly.
    pub async fn end_status(&mut self) -> Option<tonic::Status> {
        loop {
            match self.down.message().await {
                Ok(Some(_)) => continue,
                Ok(None) => return None,
                Err(e) => return Some(e),
            }
        }
    }
}
