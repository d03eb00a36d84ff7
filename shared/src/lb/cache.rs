//! An on-disk cache of species lighting, named by the solve's key digest: `sylva render` looks a
//! species up here before solving it, so an unchanged species is never solved twice on one
//! machine. (The render farm keeps the same blobs in its content-addressed blob store.)

use std::path::{Path, PathBuf};

use super::settings::LightingSettings;
use super::species::{species_key, LbError, LbKey, LbSpeciesLight, Progress, SceneLights};
use crate::species::SpeciesModel;

/// Where a species' lighting is cached: `<dir>/<key hex>.sylva-lb`.
pub fn cache_path(
    dir: &Path,
    species: &SpeciesModel,
    settings: &LightingSettings,
    lights: &SceneLights,
) -> PathBuf {
    path_for_key(dir, species_key(species, settings, lights))
}

fn path_for_key(dir: &Path, key: LbKey) -> PathBuf {
    dir.join(format!("{key}.sylva-lb"))
}

/// Whether the lighting came from the cache or was solved now.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CacheOutcome {
    /// Read from the cache; no solve.
    Hit,
    /// Solved (and written to the cache when there is one).
    Solved,
}

/// Reads the species' lighting from `dir`, or solves and stores it. A corrupt or unreadable
/// cache entry, or one holding another key's solution, is solved again and replaced (with a
/// warning); a cache that cannot be written only costs a warning. Entries are written to a
/// temporary file and renamed, so a reader never sees half a blob. The returned lighting's key is
/// always `species_key(species, settings, lights)`.
pub fn load_or_solve(
    dir: Option<&Path>,
    species: &SpeciesModel,
    settings: &LightingSettings,
    lights: &SceneLights,
    progress: &mut dyn FnMut(Progress),
) -> Result<(LbSpeciesLight, CacheOutcome), LbError> {
    load_or_solve_with(dir, species, settings, lights, &mut || {
        LbSpeciesLight::solve(species, settings, lights, progress).map(|(light, _stats)| light)
    })
}

/// [`load_or_solve`] with the solve supplied by the caller (a worker's backend, which may run it
/// on a GPU). `solve` must return the lighting of exactly `species`, `settings` and `lights`; its
/// key is checked before the result is cached, and a mismatch is an error.
pub fn load_or_solve_with<E: From<LbError>>(
    dir: Option<&Path>,
    species: &SpeciesModel,
    settings: &LightingSettings,
    lights: &SceneLights,
    solve: &mut dyn FnMut() -> Result<LbSpeciesLight, E>,
) -> Result<(LbSpeciesLight, CacheOutcome), E> {
    // Hashing the mesh and textures is the cost of a cache hit: do it once.
    let key = species_key(species, settings, lights);
    let path = dir.map(|d| path_for_key(d, key));
    if let Some(path) = &path {
        if let Some(light) = read_entry(path, key, lights) {
            return Ok((light, CacheOutcome::Hit));
        }
    }
    let light = solve()?;
    if light.key() != key {
        return Err(E::from(LbError::KeyMismatch {
            expected: key.to_string(),
            actual: light.key().to_string(),
        }));
    }
    if let Some(path) = &path {
        if let Err(e) = write_atomically(path, &light.to_bytes()) {
            tracing::warn!("cannot write LB cache entry {}: {e}", path.display());
        }
    }
    Ok((light, CacheOutcome::Solved))
}

/// The entry at `path` if it holds a readable solution for `key` (relit with `lights`); `None`,
/// with a warning for anything but a missing file, otherwise.
fn read_entry(path: &Path, key: LbKey, lights: &SceneLights) -> Option<LbSpeciesLight> {
    match std::fs::read(path) {
        Ok(bytes) => match LbSpeciesLight::from_bytes(&bytes) {
            Ok(light) if light.key() != key => {
                tracing::warn!(
                    "ignoring LB cache entry {}: it holds the solution for key {}",
                    path.display(),
                    light.key()
                );
                None
            }
            Ok(mut light) => {
                // The key leaves out what relighting can change without a new solve.
                light.set_lights(*lights);
                Some(light)
            }
            Err(e) => {
                tracing::warn!("ignoring corrupt LB cache entry {}: {e}", path.display());
                None
            }
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => {
            tracing::warn!("cannot read LB cache entry {}: {e}", path.display());
            None
        }
    }
}

fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)?;
    }
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}
