//! [`TestBackend`]: a real backend (the CPU reference or wgpu) with the hooks farm tests need — a
//! delay before each render call, a chosen tile batch, simulated device failures, NaN pixels —
//! and counters of what it was asked to do ([`BackendStats`]), so tests can act while tasks are
//! in flight and check how work reached the backend.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use sylva_core::lb::settings::LightingSettings;
use sylva_core::lb::species::{LbSpeciesLight, Progress, SceneLights};
use sylva_core::species::SpeciesModel;
use sylva_core::tile::{Tile, TileImage, TileSums};
use sylva_worker::backend::cpu::CpuBackend;
use sylva_worker::backend::{AdapterInfo, Backend, BackendError, WorkerScene};

/// What a [`TestBackend`] was asked to do, shared with the test that made it.
#[derive(Debug, Default)]
pub struct BackendStats {
    render_calls: Mutex<Vec<usize>>,
    render_times: Mutex<Vec<Duration>>,
    solves: AtomicUsize,
}

impl BackendStats {
    /// The number of tiles of each `render_tiles` call so far, in call order (a call counts as
    /// soon as it starts, before its delay).
    pub fn render_calls(&self) -> Vec<usize> {
        self.render_calls
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    /// `render_tiles` calls started so far.
    pub fn renders_started(&self) -> usize {
        self.render_calls
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .len()
    }

    /// Tiles handed to the backend so far, over all calls.
    pub fn tiles_started(&self) -> usize {
        self.render_calls().iter().sum()
    }

    /// How long the wrapped backend took for each finished `render_tiles` call (the test delay
    /// not included), in finishing order.
    pub fn render_times(&self) -> Vec<Duration> {
        self.render_times
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    /// `solve_lb` calls started so far (failed ones included).
    pub fn solves_started(&self) -> usize {
        self.solves.load(Ordering::SeqCst)
    }
}

/// A backend wrapper for tests; see the module documentation. Built with [`TestBackend::cpu`]
/// or [`TestBackend::over`], configured with the builder methods, and finished with
/// [`TestBackend::build`].
pub struct TestBackend {
    inner: Arc<dyn Backend>,
    tile_delay: Duration,
    tile_batch: Option<usize>,
    fail_tiles: bool,
    fail_batches: bool,
    fail_solves_after: Option<Duration>,
    nan_tiles: bool,
    /// The first this many render calls fail with a simulated device loss.
    fail_first_renders: usize,
    /// The first render call hangs this long before it renders.
    hang_first_render: Option<Duration>,
    /// Every render call fails as unsupported by this backend.
    unsupported_tiles: bool,
    stats: Arc<BackendStats>,
}

impl TestBackend {
    /// Over a one-thread CPU backend.
    pub fn cpu() -> anyhow::Result<Self> {
        Ok(Self::over(Arc::new(CpuBackend::new(Some(1))?)))
    }

    /// Over any backend; without further settings it behaves exactly like `inner`.
    pub fn over(inner: Arc<dyn Backend>) -> Self {
        Self {
            inner,
            tile_delay: Duration::ZERO,
            tile_batch: None,
            fail_tiles: false,
            fail_batches: false,
            fail_solves_after: None,
            nan_tiles: false,
            fail_first_renders: 0,
            hang_first_render: None,
            unsupported_tiles: false,
            stats: Arc::default(),
        }
    }

    /// Every `render_tiles` call sleeps this long first, so the worker's queue fills behind it.
    #[must_use]
    pub fn tile_delay(mut self, delay: Duration) -> Self {
        self.tile_delay = delay;
        self
    }

    /// The backend asks for batches of `tiles` tiles per `render_tiles` call.
    #[must_use]
    pub fn tile_batch(mut self, tiles: usize) -> Self {
        self.tile_batch = Some(tiles);
        self
    }

    /// Every render and every solve fails at once with a simulated device loss.
    #[must_use]
    pub fn broken(mut self) -> Self {
        self.fail_tiles = true;
        self.fail_solves_after = Some(Duration::ZERO);
        self
    }

    /// Every `render_tiles` call with more than one tile fails with a simulated device loss
    /// (single tiles render).
    #[must_use]
    pub fn failing_batches(mut self) -> Self {
        self.fail_batches = true;
        self
    }

    /// Every tile renders, then has a NaN written into one pixel: a worker that returns
    /// implausible results without reporting an error.
    #[must_use]
    pub fn nan_tiles(mut self) -> Self {
        self.nan_tiles = true;
        self
    }

    /// The first `calls` render calls fail with a simulated device loss; later ones render.
    #[must_use]
    pub fn failing_first_renders(mut self, calls: usize) -> Self {
        self.fail_first_renders = calls;
        self
    }

    /// The first render call hangs for `hang` (a device wait that does not return) before it
    /// renders; later calls render at once.
    #[must_use]
    pub fn hanging_first_render(mut self, hang: Duration) -> Self {
        self.hang_first_render = Some(hang);
        self
    }

    /// Every render call fails as not supported by this backend.
    #[must_use]
    pub fn unsupported_tiles(mut self) -> Self {
        self.unsupported_tiles = true;
        self
    }

    /// Every solve waits `delay`, then fails with a simulated device loss.
    #[must_use]
    pub fn failing_solves_after(mut self, delay: Duration) -> Self {
        self.fail_solves_after = Some(delay);
        self
    }

    /// The backend, for a worker loop, and its counters, for the test.
    pub fn build(self) -> (Arc<dyn Backend>, Arc<BackendStats>) {
        let stats = Arc::clone(&self.stats);
        (Arc::new(self), stats)
    }
}

fn device_loss() -> BackendError {
    BackendError::Device("simulated device loss".into())
}

impl TestBackend {
    /// What every render call (of `tiles` tiles, or one progressive pass) goes through first:
    /// counted, then failed, hung or delayed as configured.
    fn before_render(&self, tiles: usize) -> Result<(), BackendError> {
        let call = {
            let mut calls = self
                .stats
                .render_calls
                .lock()
                .unwrap_or_else(PoisonError::into_inner);
            calls.push(tiles);
            calls.len()
        };
        if self.unsupported_tiles {
            return Err(BackendError::Unsupported(
                "this test backend renders no tiles".into(),
            ));
        }
        if self.fail_tiles || (self.fail_batches && tiles > 1) || call <= self.fail_first_renders {
            return Err(device_loss());
        }
        if let (1, Some(hang)) = (call, self.hang_first_render) {
            std::thread::sleep(hang);
        }
        std::thread::sleep(self.tile_delay);
        Ok(())
    }
}

impl Backend for TestBackend {
    fn describe(&self) -> AdapterInfo {
        self.inner.describe()
    }

    fn tile_batch(&self) -> usize {
        self.tile_batch.unwrap_or_else(|| self.inner.tile_batch())
    }

    fn render_tiles(
        &self,
        scene: &WorkerScene,
        tiles: &[Tile],
    ) -> Result<Vec<TileImage>, BackendError> {
        self.before_render(tiles.len())?;
        let started = Instant::now();
        let mut images = self.inner.render_tiles(scene, tiles);
        if self.nan_tiles {
            if let Ok(images) = &mut images {
                for image in images {
                    image.combined[0][0] = f32::NAN;
                }
            }
        }
        self.stats
            .render_times
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .push(started.elapsed());
        images
    }

    fn render_tile_samples(
        &self,
        scene: &WorkerScene,
        tile: Tile,
        samples: std::ops::Range<u32>,
    ) -> Result<TileSums, BackendError> {
        self.before_render(1)?;
        let started = Instant::now();
        let mut sums = self.inner.render_tile_samples(scene, tile, samples);
        if self.nan_tiles {
            if let Ok(sums) = &mut sums {
                sums.direct[0][0] = f32::NAN;
            }
        }
        self.stats
            .render_times
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .push(started.elapsed());
        sums
    }

    fn solve_lb(
        &self,
        species: &SpeciesModel,
        settings: &LightingSettings,
        lights: &SceneLights,
        progress: &mut (dyn FnMut(Progress) + Send),
    ) -> Result<LbSpeciesLight, BackendError> {
        self.stats.solves.fetch_add(1, Ordering::SeqCst);
        if let Some(delay) = self.fail_solves_after {
            std::thread::sleep(delay);
            return Err(device_loss());
        }
        self.inner.solve_lb(species, settings, lights, progress)
    }
}
