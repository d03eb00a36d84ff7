//! Frame sequences: the optional `[sequence]` table of `scene.toml`, which makes one scene many
//! frames — a camera path (keyframes interpolated, or an explicit list of cameras) and/or a list
//! of sun times (a shadow study).
//!
//! Owns the serde types of `[sequence]`, their validation against the rest of the scene, and the
//! derivation of each frame's single-frame scene ([`crate::scene::Scene::frame`]): the scene
//! without `[sequence]`, with the frame's camera pose and sun. Frames are numbered from 0 here
//! and from 1 in keyframes and in output file names (`frame_0001.png`).
//!
//! Camera keyframes are interpolated per frame in position, look-at point and field of view,
//! `linear`ly (the default) or with a uniform Catmull-Rom spline through the keys (end keys
//! repeated, so the path passes through every key and starts and ends on the first and last);
//! frames before the first key or after the last hold that key's pose.

use serde::{Deserialize, Serialize};

use crate::scene::{Camera, Scene, SceneError, Sun};

/// Largest accepted number of frames in one scene.
pub const MAX_FRAMES: u32 = 10_000;

/// `[sequence]`: the frames of one scene.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sequence {
    /// Number of frames. Needed with `camera_keys` unless `sun_times` gives the count; when
    /// given with a list (`cameras`, `sun_times`), it must equal the list's length.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frames: Option<u32>,
    /// A shadow study: the time of each frame's sun (RFC 3339 with a UTC offset), at the place
    /// of `[sun]` (which must be given as `time`, `latitude_deg` and `longitude_deg`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sun_times: Vec<String>,
    /// A camera path as one pose per frame.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<CameraPose>,
    /// A camera path as keyframes, interpolated by `interpolation`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub camera_keys: Vec<CameraKey>,
    /// How `camera_keys` are interpolated: `linear` (default) or `catmull_rom`.
    #[serde(default, skip_serializing_if = "is_default")]
    pub interpolation: Interpolation,
}

/// One camera pose of a path; the image size stays that of `[camera]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraPose {
    /// Eye position, metres.
    pub position: [f32; 3],
    /// The point looked at, metres.
    pub look_at: [f32; 3],
    /// Vertical field of view, degrees; default that of `[camera]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vertical_fov_deg: Option<f32>,
}

/// One camera keyframe: a pose at a 1-based frame number.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraKey {
    /// The frame, 1-based, in `1..=frames`; keys in increasing order.
    pub frame: u32,
    /// Eye position, metres.
    pub position: [f32; 3],
    /// The point looked at, metres.
    pub look_at: [f32; 3],
    /// Vertical field of view, degrees; default that of `[camera]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vertical_fov_deg: Option<f32>,
}

/// How camera keyframes are interpolated.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Interpolation {
    /// Straight lines between keys.
    #[default]
    Linear,
    /// A uniform Catmull-Rom spline through the keys (C¹-smooth at the keys).
    CatmullRom,
}

fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}

impl Sequence {
    /// The number of frames the sequence describes (checked by [`Self::validate`]).
    pub fn frame_count(&self) -> u32 {
        if let Some(n) = self.frames {
            return n;
        }
        let lists = [self.sun_times.len(), self.cameras.len()];
        u32::try_from(lists.into_iter().max().unwrap_or(0)).unwrap_or(u32::MAX)
    }

    /// Checks the sequence against `scene` (its `[camera]` and `[sun]`): counts agree and are
    /// within [`MAX_FRAMES`], keys are in order and inside the frames, one form of camera path,
    /// every frame's camera is valid, and every sun time has a place and a sun above the horizon.
    pub(crate) fn validate(&self, scene: &Scene) -> Result<(), SceneError> {
        let field = |name: &str| format!("sequence.{name}");
        if !self.cameras.is_empty() && !self.camera_keys.is_empty() {
            return Err(SceneError::field(
                field("camera_keys"),
                "give the camera path either as `cameras` (one per frame) or as `camera_keys`, \
                 not both",
            ));
        }
        let mut counts: Vec<(&str, usize)> = Vec::new();
        if let Some(n) = self.frames {
            counts.push(("frames", n as usize));
        }
        if !self.sun_times.is_empty() {
            counts.push(("sun_times", self.sun_times.len()));
        }
        if !self.cameras.is_empty() {
            counts.push(("cameras", self.cameras.len()));
        }
        let Some(&(_, n)) = counts.first() else {
            return Err(SceneError::field(
                field("frames"),
                "a sequence needs `frames` (with `camera_keys`), `cameras` or `sun_times`",
            ));
        };
        if let Some(&(other, m)) = counts.iter().find(|(_, m)| *m != n) {
            let listed: Vec<String> = counts.iter().map(|(k, c)| format!("{k}: {c}")).collect();
            return Err(SceneError::field(
                field(other),
                format!(
                    "the frame counts disagree ({}); {other} gives {m}",
                    listed.join(", ")
                ),
            ));
        }
        if n == 0 || n > MAX_FRAMES as usize {
            return Err(SceneError::field(
                field(counts[0].0),
                format!("{n} frames is outside the allowed range 1..={MAX_FRAMES}"),
            ));
        }
        let mut previous = 0;
        for (i, key) in self.camera_keys.iter().enumerate() {
            if key.frame == 0 || key.frame as usize > n || key.frame <= previous {
                return Err(SceneError::field(
                    format!("sequence.camera_keys[{i}].frame"),
                    format!(
                        "{} must be in 1..={n} and after the previous key's frame ({previous})",
                        key.frame
                    ),
                ));
            }
            previous = key.frame;
        }
        if !self.sun_times.is_empty() && scene.sun.place.is_none() {
            return Err(SceneError::field(
                field("sun_times"),
                "sun times need the place of the sun: give [sun] as time, latitude_deg and \
                 longitude_deg",
            ));
        }
        for frame in 0..n as u32 {
            let camera = self.camera(scene, frame);
            if !self.cameras.is_empty() {
                camera.check(&format!("sequence.cameras[{frame}]"))?;
            } else if !self.camera_keys.is_empty() {
                camera.check("camera").map_err(|e| {
                    SceneError::field(
                        "sequence.camera_keys",
                        format!("the interpolated camera of frame {}: {e}", frame + 1),
                    )
                })?;
            }
            self.sun(scene, frame).map_err(|message| {
                SceneError::field(format!("sequence.sun_times[{frame}]"), message)
            })?;
        }
        Ok(())
    }

    /// The camera of frame `frame` (0-based): `[camera]` with the path's pose of that frame.
    pub(crate) fn camera(&self, scene: &Scene, frame: u32) -> Camera {
        let mut camera = scene.camera.clone();
        let pose = if let Some(p) = self.cameras.get(frame as usize) {
            Some((p.position, p.look_at, p.vertical_fov_deg))
        } else if self.camera_keys.is_empty() {
            None
        } else {
            Some(self.interpolate(frame + 1, camera.vertical_fov_deg))
        };
        if let Some((position, look_at, fov)) = pose {
            camera.position = position;
            camera.look_at = look_at;
            if let Some(fov) = fov {
                camera.vertical_fov_deg = fov;
            }
        }
        camera
    }

    /// The sun of frame `frame` (0-based): `[sun]`, at the frame's time when there are sun
    /// times; the error says why that sun is not valid (below the horizon, a malformed time).
    pub(crate) fn sun(&self, scene: &Scene, frame: u32) -> Result<Sun, String> {
        match self.sun_times.get(frame as usize) {
            None => Ok(scene.sun.clone()),
            Some(time) => scene
                .sun
                .at_time(time)
                .map_err(|e| e.replacen("sun.time: ", "", 1)),
        }
    }

    /// The interpolated pose at 1-based frame `frame`: position, look-at point and field of
    /// view (`default_fov` where a key gives none).
    fn interpolate(&self, frame: u32, default_fov: f32) -> ([f32; 3], [f32; 3], Option<f32>) {
        let keys = &self.camera_keys;
        let value = |k: &CameraKey| -> [f32; 7] {
            let fov = k.vertical_fov_deg.unwrap_or(default_fov);
            [
                k.position[0],
                k.position[1],
                k.position[2],
                k.look_at[0],
                k.look_at[1],
                k.look_at[2],
                fov,
            ]
        };
        // The last key at or before the frame, and the first after it.
        let after = keys.partition_point(|k| k.frame <= frame);
        let v = if after == 0 {
            value(&keys[0])
        } else if after == keys.len() {
            value(&keys[keys.len() - 1])
        } else {
            let (a, b) = (after - 1, after);
            let t = (frame - keys[a].frame) as f32 / (keys[b].frame - keys[a].frame) as f32;
            let (p1, p2) = (value(&keys[a]), value(&keys[b]));
            match self.interpolation {
                Interpolation::Linear => std::array::from_fn(|c| p1[c] + (p2[c] - p1[c]) * t),
                Interpolation::CatmullRom => {
                    let p0 = value(&keys[a.saturating_sub(1)]);
                    let p3 = value(&keys[(b + 1).min(keys.len() - 1)]);
                    std::array::from_fn(|c| catmull_rom(p0[c], p1[c], p2[c], p3[c], t))
                }
            }
        };
        let fov_given = keys.iter().any(|k| k.vertical_fov_deg.is_some());
        (
            [v[0], v[1], v[2]],
            [v[3], v[4], v[5]],
            fov_given.then_some(v[6]),
        )
    }
}

/// The uniform Catmull-Rom spline between `p1` (t = 0) and `p2` (t = 1).
fn catmull_rom(p0: f32, p1: f32, p2: f32, p3: f32, t: f32) -> f32 {
    let (t2, t3) = (t * t, t * t * t);
    0.5 * (2.0 * p1
        + (p2 - p0) * t
        + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * t2
        + (3.0 * p1 - p0 - 3.0 * p2 + p3) * t3)
}

impl Scene {
    /// How many frames the scene renders: its sequence's count, 1 without `[sequence]`.
    pub fn frame_count(&self) -> u32 {
        self.sequence.as_ref().map_or(1, Sequence::frame_count)
    }

    /// The single-frame scene of frame `frame` (0-based, below [`Self::frame_count`]): no
    /// `[sequence]`, the frame's camera and sun. A scene without a sequence is frame 0 of
    /// itself. The scene must be valid ([`Scene::validate`] checked every frame).
    pub fn frame(&self, frame: u32) -> Result<Scene, SceneError> {
        let count = self.frame_count();
        if frame >= count {
            return Err(SceneError::field(
                "sequence",
                format!("frame {frame} is not among the scene's {count} frames (0-based)"),
            ));
        }
        let mut single = self.clone();
        let Some(seq) = single.sequence.take() else {
            return Ok(single);
        };
        single.camera = seq.camera(self, frame);
        single.sun = seq
            .sun(self, frame)
            .map_err(|m| SceneError::field(format!("sequence.sun_times[{frame}]"), m))?;
        Ok(single)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn scene(extra: &str) -> Result<Scene, SceneError> {
        Scene::from_toml_str(&format!(
            "[[species]]\nname = \"m\"\nprocedural = {{ preset = \"red_maple\" }}\n\n\
             [camera]\nposition = [0.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n\
             vertical_fov_deg = 40.0\n\n{extra}\n"
        ))
    }

    const MUNICH: &str = "[sun]\ntime = \"2026-06-21T12:00:00+02:00\"\nlatitude_deg = 48.137\n\
                          longitude_deg = 11.575\n";

    #[test]
    fn a_scene_without_a_sequence_is_one_frame_of_itself() {
        let s = scene("").unwrap();
        assert_eq!(s.frame_count(), 1);
        assert_eq!(s.frame(0).unwrap(), s);
        assert!(s.frame(1).is_err());
        assert!(!s.to_toml_string().contains("sequence"));
    }

    #[test]
    fn linear_keys_give_the_keys_at_their_frames_and_straight_lines_between() {
        let s = scene(
            "[sequence]\nframes = 5\n\
             [[sequence.camera_keys]]\nframe = 1\nposition = [0.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n\
             [[sequence.camera_keys]]\nframe = 5\nposition = [4.0, -10.0, 6.0]\nlook_at = [4.0, 0.0, 2.0]\nvertical_fov_deg = 60.0\n",
        )
        .unwrap();
        assert_eq!(s.frame_count(), 5);
        let cams: Vec<Camera> = (0..5).map(|f| s.frame(f).unwrap().camera).collect();
        assert_eq!(cams[0].position, [0.0, -10.0, 2.0]);
        assert_eq!(
            cams[0].vertical_fov_deg, 40.0,
            "a key without fov takes [camera]'s"
        );
        assert_eq!(cams[4].position, [4.0, -10.0, 6.0]);
        assert_eq!(cams[4].vertical_fov_deg, 60.0);
        assert_eq!(cams[1].position, [1.0, -10.0, 3.0]);
        assert_eq!(cams[2].look_at, [2.0, 0.0, 2.0]);
        assert_eq!(cams[2].vertical_fov_deg, 50.0);
        for c in &cams {
            assert_eq!((c.width, c.height), (s.camera.width, s.camera.height));
        }
        let f = s.frame(2).unwrap();
        assert!(f.sequence.is_none());
        assert_eq!(f.sun, s.sun);
    }

    #[test]
    fn catmull_rom_keys_pass_through_every_key_and_curve_between() {
        let s = scene(
            "[sequence]\nframes = 7\ninterpolation = \"catmull_rom\"\n\
             [[sequence.camera_keys]]\nframe = 1\nposition = [0.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n\
             [[sequence.camera_keys]]\nframe = 4\nposition = [3.0, -10.0, 5.0]\nlook_at = [0.0, 0.0, 2.0]\n\
             [[sequence.camera_keys]]\nframe = 7\nposition = [6.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n",
        )
        .unwrap();
        let z: Vec<f32> = (0..7)
            .map(|f| s.frame(f).unwrap().camera.position[2])
            .collect();
        assert_eq!((z[0], z[3], z[6]), (2.0, 5.0, 2.0));
        // A linear path would be at 4.0 one frame from the top; the spline rounds the corner.
        assert!(z[2] > 4.0 && z[2] < 5.0, "{z:?}");
        assert!(
            (z[2] - z[4]).abs() < 1e-5,
            "symmetric keys give a symmetric path: {z:?}"
        );
    }

    #[test]
    fn sun_times_give_each_frame_the_solar_position_of_its_time() {
        let s = scene(&format!(
            "{MUNICH}\n[sequence]\nsun_times = [\"2026-06-21T09:00:00+02:00\", \
             \"2026-06-21T13:00:00+02:00\", \"2026-06-21T17:00:00+02:00\"]\n"
        ))
        .unwrap();
        assert_eq!(s.frame_count(), 3);
        let suns: Vec<Sun> = (0..3).map(|f| s.frame(f).unwrap().sun).collect();
        for (sun, time) in suns.iter().zip(&s.sequence.as_ref().unwrap().sun_times) {
            let p = crate::solar::solar_position(
                &crate::solar::Rfc3339Time::parse(time).unwrap(),
                48.137,
                11.575,
            );
            assert_eq!(sun.elevation_deg, p.elevation_deg as f32);
            assert_eq!(sun.place.as_ref().unwrap().time, *time);
        }
        // Near the summer solstice in Munich, the sun is highest around 13:00 CEST.
        assert!(
            suns[1].elevation_deg > suns[0].elevation_deg + 20.0,
            "{suns:?}"
        );
        assert!(
            suns[1].elevation_deg > suns[2].elevation_deg + 20.0,
            "{suns:?}"
        );
        assert!(suns[0].azimuth_deg != suns[2].azimuth_deg);
        // Every frame keeps the scene's camera.
        assert_eq!(s.frame(1).unwrap().camera, s.camera);
    }

    #[test]
    fn a_sequence_round_trips_through_toml() {
        let s = scene(&format!(
            "{MUNICH}\n[sequence]\nsun_times = [\"2026-06-21T09:00:00+02:00\", \"2026-06-21T10:00:00+02:00\"]\n\
             [[sequence.cameras]]\nposition = [0.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n\
             [[sequence.cameras]]\nposition = [1.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\nvertical_fov_deg = 30.0\n"
        ))
        .unwrap();
        let text = s.to_toml_string();
        assert!(
            text.contains("[sequence]") && text.contains("[[sequence.cameras]]"),
            "{text}"
        );
        assert_eq!(Scene::from_toml_str(&text).unwrap(), s);
        assert_eq!(s.frame(1).unwrap().camera.vertical_fov_deg, 30.0);
        // A frame's own scene has no sequence and reads back as itself.
        let f = s.frame(1).unwrap();
        assert_eq!(Scene::from_toml_str(&f.to_toml_string()).unwrap(), f);
    }

    #[test]
    fn invalid_sequences_are_refused_naming_the_field() {
        let cases: &[(&str, &str, &str)] = &[
            ("[sequence]\n", "sequence.frames", "needs `frames`"),
            ("[sequence]\nframes = 0\n", "sequence.frames", "outside the allowed range"),
            ("[sequence]\nframes = 10001\n", "sequence.frames", "outside the allowed range"),
            (
                "[sequence]\nframes = 3\n[[sequence.cameras]]\nposition = [1.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n",
                "sequence.cameras",
                "frame counts disagree",
            ),
            (
                "[sequence]\nframes = 3\n[[sequence.camera_keys]]\nframe = 4\nposition = [1.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n",
                "sequence.camera_keys[0].frame",
                "must be in 1..=3",
            ),
            (
                "[sequence]\nframes = 3\n[[sequence.camera_keys]]\nframe = 2\nposition = [1.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n\
                 [[sequence.camera_keys]]\nframe = 2\nposition = [1.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n",
                "sequence.camera_keys[1].frame",
                "after the previous key",
            ),
            (
                "[sequence]\n[[sequence.cameras]]\nposition = [1.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n\
                 [[sequence.camera_keys]]\nframe = 1\nposition = [1.0, -10.0, 2.0]\nlook_at = [0.0, 0.0, 2.0]\n",
                "sequence.camera_keys",
                "not both",
            ),
            (
                "[sequence]\n[[sequence.cameras]]\nposition = [1.0, -10.0, 2.0]\nlook_at = [1.0, -10.0, 2.0]\n",
                "sequence.cameras[0].look_at",
                "must differ",
            ),
            (
                "[sequence]\nsun_times = [\"2026-06-21T09:00:00+02:00\"]\n",
                "sequence.sun_times",
                "place of the sun",
            ),
        ];
        for (extra, field, message) in cases {
            let e = scene(extra).expect_err(extra);
            assert_eq!(e.field.as_deref(), Some(*field), "{e}");
            assert!(e.to_string().contains(message), "{message}: {e}");
        }
        let night = scene(&format!(
            "{MUNICH}\n[sequence]\nsun_times = [\"2026-06-21T12:00:00+02:00\", \"2026-06-21T23:00:00+02:00\"]\n"
        ))
        .expect_err("a night frame");
        assert_eq!(night.field.as_deref(), Some("sequence.sun_times[1]"));
        let text = night.to_string();
        assert!(
            text.contains("below the horizon") && text.contains("2026-06-21T23:00:00+02:00"),
            "{text}"
        );
        assert!(night.line.is_some(), "{night:?}");
    }
}
