//! The record's view channels: what Foxglove (or any MCAP reader) shows of a run without knowing
//! the blocks — `/rodloop/scene` (a `foxglove.SceneUpdate`: the actual, desired and estimated arm
//! as line strips, the sensor's last frame as spheres, one per marker, and the estimate's
//! uncertainty as its 2σ position ellipsoids, one per node, in the frame `base`),
//! `/rodloop/errors` (the sup-norms of `errors.csv`) and `/rodloop/tip` (the true and estimated
//! tip, and the estimated tip's standard deviations), every `output.view_hz`.
//!
//! The scene uses the Foxglove SDK's own protobuf schema (its `FileDescriptorSet`, as Foxglove
//! publishes it); errors and tip are JSON with a JSON schema, so a Plot panel reads their fields.

use foxglove::schemas::{
    line_primitive, Color, LinePrimitive, Point3, Pose, Quaternion, SceneEntity, SceneUpdate,
    SpherePrimitive, Vector3,
};
use foxglove::Encode;
use nalgebra::Matrix3;
use rodloop_controller::tracking::SupErrors;
use rodloop_controller::trajectory::ArcTrajectory;
use rodloop_shared::cosserat::{RodState, V3};
use serde::Serialize;

pub const SCENE_TOPIC: &str = "/rodloop/scene";
pub const ERRORS_TOPIC: &str = "/rodloop/errors";
pub const TIP_TOPIC: &str = "/rodloop/tip";

/// The frame every entity of the scene is drawn in: origin at the clamped base (node 0), axes
/// those of the base's orientation.
pub const FRAME: &str = "base";

const ERRORS_SCHEMA: &str = r#"{
  "title": "rodloop.Errors",
  "description": "Sup-norms over the nodes of the tracking (e_*) and estimation (eps_*) errors at time t, as in errors.csv; an estimation error is null when the run has no Truth to measure it against",
  "type": "object",
  "properties": {
    "t": { "type": "number", "description": "simulated time, s" },
    "e_p": { "type": "number", "description": "position tracking error, m" },
    "e_R": { "type": "number", "description": "rotation tracking error, rad" },
    "e_v": { "type": "number", "description": "velocity tracking error, m/s" },
    "e_w": { "type": "number", "description": "angular velocity tracking error, rad/s" },
    "eps_p": { "type": ["number", "null"], "description": "position estimation error, m" },
    "eps_R": { "type": ["number", "null"], "description": "rotation estimation error, rad" },
    "eps_v": { "type": ["number", "null"], "description": "velocity estimation error, m/s" },
    "eps_w": { "type": ["number", "null"], "description": "angular velocity estimation error, rad/s" }
  }
}"#;

const TIP_SCHEMA: &str = r#"{
  "title": "rodloop.Tip",
  "description": "The tip (the last node) at time t in the frame base, m: the true one (null without Truth), the estimate and the standard deviations of the estimate along the frame's axes (the square roots of its position covariance's diagonal; null without an estimator)",
  "type": "object",
  "properties": {
    "t": { "type": "number", "description": "simulated time, s" },
    "truth": { "type": ["object", "null"], "properties": { "x": { "type": "number" }, "y": { "type": "number" }, "z": { "type": "number" } } },
    "estimate": { "type": ["object", "null"], "properties": { "x": { "type": "number" }, "y": { "type": "number" }, "z": { "type": "number" } } },
    "estimate_std": { "type": ["object", "null"], "properties": { "x": { "type": "number" }, "y": { "type": "number" }, "z": { "type": "number" } } }
  }
}"#;

#[derive(Serialize)]
struct Errors {
    t: f64,
    e_p: f64,
    #[serde(rename = "e_R")]
    e_r: f64,
    e_v: f64,
    e_w: f64,
    eps_p: f64,
    #[serde(rename = "eps_R")]
    eps_r: f64,
    eps_v: f64,
    eps_w: f64,
}

#[derive(Serialize)]
struct Xyz {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Serialize)]
struct Tip {
    t: f64,
    truth: Option<Xyz>,
    estimate: Option<Xyz>,
    estimate_std: Option<Xyz>,
}

/// One view frame: what the recorder knows of tick k.
pub struct Frame<'a> {
    pub t: f64,
    /// The arm's true state (`None` from a driver without Truth).
    pub actual: Option<&'a RodState>,
    /// The estimate (`None` without an estimator).
    pub estimate: Option<&'a RodState>,
    pub tracking: &'a SupErrors,
    pub estimation: &'a SupErrors,
    /// The markers' measured positions in the last frame that arrived (`None` before the
    /// first; a frame arrives `sensor.latency_ms` after its capture).
    pub markers: Option<&'a [V3]>,
    /// The estimate's position covariance at each of its nodes, world frame, m² (the Estimate's
    /// `p_cov`; `None` without an estimator).
    pub uncertainty: Option<&'a [Matrix3<f64>]>,
}

/// The entity ids of the scene.
pub const ENTITIES: [&str; 5] = ["actual", "desired", "estimate", "markers", "uncertainty"];

/// The diameter of a marker's sphere, m (a tracker's marker ball).
const MARKER_DIAMETER: f64 = 0.015;

/// The ellipsoids' radius in standard deviations: 2σ (a Gaussian's 2σ ellipsoid in 3-D holds
/// 74 % of its mass, χ²₃(4)).
const ELLIPSOID_SIGMAS: f64 = 2.0;

/// The scene kept between frames: its points are refreshed in place, so a frame allocates
/// nothing once the first has been written.
pub struct View {
    base: V3,
    base_rotation_t: Matrix3<f64>,
    /// The arc lengths s_i of each entity's points: the actual and the desired arm at the
    /// plant's nodes, the estimate at the estimator's.
    arcs: [Vec<f64>; 3],
    tr: ArcTrajectory,
    /// Which of [`ENTITIES`] the run has (the actual arm needs Truth, the estimate and its
    /// uncertainty an estimator, the markers a sensor with markers).
    shown: [bool; 5],
    /// The markers' count and one marker's sphere (its position set per frame).
    markers: usize,
    sphere: SpherePrimitive,
    scene: SceneUpdate,
    /// The encoded scene, errors and tip of the last frame.
    bytes: [Vec<u8>; 3],
}

/// (topic, schema name, schema encoding, schema data, message encoding) of each view channel.
pub fn channels() -> [(&'static str, String, String, Vec<u8>, &'static str); 3] {
    let scene = SceneUpdate::get_schema().expect("the SDK's SceneUpdate has a schema");
    [
        (
            SCENE_TOPIC,
            scene.name,
            scene.encoding,
            scene.data.into_owned(),
            "protobuf",
        ),
        (
            ERRORS_TOPIC,
            "rodloop.Errors".into(),
            "jsonschema".into(),
            ERRORS_SCHEMA.as_bytes().to_vec(),
            "json",
        ),
        (
            TIP_TOPIC,
            "rodloop.Tip".into(),
            "jsonschema".into(),
            TIP_SCHEMA.as_bytes().to_vec(),
            "json",
        ),
    ]
}

/// The pose at `p` with the frame's axes.
fn pose(p: Vector3) -> Pose {
    Pose {
        position: Some(p),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    }
}

/// An arm: one line strip of `points` points.
fn entity(id: &str, color: Color, thickness: f64, points: usize) -> SceneEntity {
    SceneEntity {
        frame_id: FRAME.into(),
        id: id.into(),
        frame_locked: true,
        lines: vec![LinePrimitive {
            r#type: line_primitive::Type::LineStrip as i32,
            pose: Some(pose(Vector3::default())),
            thickness,
            scale_invariant: false,
            points: vec![Point3::default(); points],
            color: Some(color),
            ..Default::default()
        }],
        ..Default::default()
    }
}

impl View {
    /// `reference`: the run's state at tick 0 on the actual arm's grid (length `length`), whose
    /// node 0 is the clamped base; `model`: the estimate's grid (nodes, length); `truth`,
    /// `estimator`: whether the run has the actual arm and the estimate; `markers`: the sensor's
    /// marker count (0: no markers drawn).
    pub fn new(
        reference: &RodState,
        length: f64,
        model: (usize, f64),
        tr: ArcTrajectory,
        (truth, estimator): (bool, bool),
        markers: usize,
    ) -> View {
        let n = reference.nodes();
        let grid = |n: usize, l: f64| (0..n).map(|i| l * i as f64 / (n - 1) as f64).collect();
        let arcs: [Vec<f64>; 3] = [grid(n, length), grid(n, length), grid(model.0, model.1)];
        // the figures' colours: the actual arm blue, the desired black, the estimate orange
        let colors = [
            Color {
                r: 0.12,
                g: 0.47,
                b: 0.71,
                a: 1.0,
            },
            Color {
                r: 0.0,
                g: 0.0,
                b: 0.0,
                a: 0.8,
            },
            Color {
                r: 1.0,
                g: 0.5,
                b: 0.05,
                a: 1.0,
            },
        ];
        let shown = [truth, true, estimator, markers > 0, estimator];
        let mut entities: Vec<SceneEntity> = (0..3)
            .filter(|&k| shown[k])
            .map(|k| {
                entity(
                    ENTITIES[k],
                    colors[k],
                    [0.012, 0.006, 0.008][k],
                    arcs[k].len(),
                )
            })
            .collect();
        // the markers green, as spheres: no line joins them (they are what the camera saw)
        let sphere = SpherePrimitive {
            pose: Some(pose(Vector3::default())),
            size: Some(Vector3 {
                x: MARKER_DIAMETER,
                y: MARKER_DIAMETER,
                z: MARKER_DIAMETER,
            }),
            color: Some(Color {
                r: 0.17,
                g: 0.63,
                b: 0.17,
                a: 1.0,
            }),
        };
        if shown[3] {
            entities.push(SceneEntity {
                frame_id: FRAME.into(),
                id: ENTITIES[3].into(),
                frame_locked: true,
                spheres: Vec::with_capacity(markers),
                ..Default::default()
            });
        }
        if shown[4] {
            // the estimate's orange, translucent: one ellipsoid per node (sized per frame)
            let ellipsoid = SpherePrimitive {
                color: Some(Color {
                    r: 1.0,
                    g: 0.5,
                    b: 0.05,
                    a: 0.3,
                }),
                ..sphere
            };
            entities.push(SceneEntity {
                frame_id: FRAME.into(),
                id: ENTITIES[4].into(),
                frame_locked: true,
                spheres: vec![ellipsoid; model.0],
                ..Default::default()
            });
        }
        View {
            base: reference.position(0),
            base_rotation_t: reference.rotation(0).transpose(),
            arcs,
            tr,
            shown,
            markers,
            sphere,
            scene: SceneUpdate {
                deletions: Vec::new(),
                entities,
            },
            bytes: Default::default(),
        }
    }

    /// A global position in the frame [`FRAME`].
    fn local(&self, p: V3) -> Point3 {
        let q = self.base_rotation_t * (p - self.base);
        Point3 {
            x: q.x,
            y: q.y,
            z: q.z,
        }
    }

    /// The scene, errors and tip messages of `frame`, encoded.
    /// The desired motion the scene draws (its setpoints go in as their time comes).
    pub fn trajectory_mut(&mut self) -> &mut ArcTrajectory {
        &mut self.tr
    }

    pub fn encode(&mut self, frame: &Frame) -> [&[u8]; 3] {
        self.scene(frame);
        self.errors(frame);
        self.tip(frame);
        let [scene, errors, tip] = &self.bytes;
        [scene.as_slice(), errors.as_slice(), tip.as_slice()]
    }

    /// The scene (protobuf).
    fn scene(&mut self, frame: &Frame) {
        let stamp = timestamp(frame.t);
        let mut at = 0;
        for k in 0..3 {
            if !self.shown[k] {
                continue;
            }
            for i in 0..self.arcs[k].len() {
                let p = match k {
                    0 => frame.actual.map(|x| x.position(i)),
                    1 => Some(self.tr.at(self.arcs[k][i], frame.t).p),
                    _ => frame.estimate.map(|x| x.position(i)),
                };
                let q = p.map_or(Point3::default(), |p| self.local(p));
                self.scene.entities[at].lines[0].points[i] = q;
            }
            self.scene.entities[at].timestamp = Some(stamp);
            at += 1;
        }
        if self.shown[3] {
            // before the first frame has arrived the entity has no spheres; its capacity was
            // reserved for all, so neither branch allocates
            let seen = frame
                .markers
                .map_or(&[][..], |m| &m[..m.len().min(self.markers)]);
            let (base, rt) = (self.base, self.base_rotation_t);
            let spheres = &mut self.scene.entities[at].spheres;
            spheres.resize(seen.len(), self.sphere);
            for (sphere, p) in spheres.iter_mut().zip(seen) {
                let q = rt * (p - base);
                sphere.pose = Some(pose(Vector3 {
                    x: q.x,
                    y: q.y,
                    z: q.z,
                }));
            }
            self.scene.entities[at].timestamp = Some(stamp);
            at += 1;
        }
        if self.shown[4] {
            self.ellipsoids(frame, at);
            self.scene.entities[at].timestamp = Some(stamp);
        }
        self.bytes[0].clear();
        self.scene
            .encode(&mut self.bytes[0])
            .expect("a Vec grows to any message");
    }

    /// The 2σ ellipsoid of each estimated node's position in entity `at`: centred on the
    /// node, its axes the eigenvectors of the covariance in the frame [`FRAME`],
    /// Σ_base = R_baseᵀ Σ R_base (Σ = V Λ Vᵀ, V a rotation), its diameters 2·2√λ (a
    /// SpherePrimitive's size is its extent along its own axes).
    fn ellipsoids(&mut self, frame: &Frame, at: usize) {
        let (Some(x), Some(cov)) = (frame.estimate, frame.uncertainty) else {
            return;
        };
        let rt = self.base_rotation_t;
        for (i, sphere) in self.scene.entities[at].spheres.iter_mut().enumerate() {
            let Some(c) = cov.get(i) else { break };
            let q = rt * (x.position(i) - self.base);
            let local = rt * c * rt.transpose();
            let eig = nalgebra::SymmetricEigen::new(local);
            let mut v = eig.eigenvectors;
            if v.determinant() < 0.0 {
                v.set_column(2, &(-v.column(2)));
            }
            let r = nalgebra::UnitQuaternion::from_rotation_matrix(
                &nalgebra::Rotation3::from_matrix_unchecked(v),
            );
            let d = |k: usize| 2.0 * ELLIPSOID_SIGMAS * eig.eigenvalues[k].max(0.0).sqrt();
            sphere.pose = Some(Pose {
                position: Some(Vector3 {
                    x: q.x,
                    y: q.y,
                    z: q.z,
                }),
                orientation: Some(Quaternion {
                    x: r.i,
                    y: r.j,
                    z: r.k,
                    w: r.w,
                }),
            });
            sphere.size = Some(Vector3 {
                x: d(0),
                y: d(1),
                z: d(2),
            });
        }
    }

    /// The errors (JSON; NaN — an error there is nothing to measure by — is null).
    fn errors(&mut self, frame: &Frame) {
        let (e, eps) = (frame.tracking, frame.estimation);
        let msg = Errors {
            t: frame.t,
            e_p: e.p,
            e_r: e.r,
            e_v: e.v,
            e_w: e.w,
            eps_p: eps.p,
            eps_r: eps.r,
            eps_v: eps.v,
            eps_w: eps.w,
        };
        self.bytes[1].clear();
        serde_json::to_writer(&mut self.bytes[1], &msg).expect("numbers serialize");
    }

    /// The tips (JSON).
    fn tip(&mut self, frame: &Frame) {
        let tip = |x: Option<&RodState>| {
            x.map(|x| {
                let p = self.local(x.position(x.nodes() - 1));
                Xyz {
                    x: p.x,
                    y: p.y,
                    z: p.z,
                }
            })
        };
        let rt = self.base_rotation_t;
        let std = frame.uncertainty.and_then(|c| c.last()).map(|c| {
            let local = rt * c * rt.transpose();
            let s = |k: usize| local[(k, k)].max(0.0).sqrt();
            Xyz {
                x: s(0),
                y: s(1),
                z: s(2),
            }
        });
        let msg = Tip {
            t: frame.t,
            truth: tip(frame.actual),
            estimate: tip(frame.estimate),
            estimate_std: std,
        };
        self.bytes[2].clear();
        serde_json::to_writer(&mut self.bytes[2], &msg).expect("numbers serialize");
    }
}

fn timestamp(t: f64) -> foxglove::schemas::Timestamp {
    let ns = (t * 1e9).round() as u64;
    foxglove::schemas::Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}
