//! `rodloop role ros`: the arm on ROS 2 topics. A node of the ROS graph as rmw_zenoh
//! (`rmw_zenoh_cpp`) builds one, on a Zenoh peer of its own, publishing the run's state at
//! `ros.rate_hz` and listening for setpoints; the wire format is [`rodloop_ros`]'s
//! (docs/ros2.md).
//!
//! It is off the loop's path: it reads the observer copies `rodloop/observe/<topic>` the
//! launcher republishes every recorded block to ([`Observed`]), whose buffers overflow safely —
//! a role that falls behind or hangs loses blocks and holds nobody up — and it holds no port of
//! the loop's services. The launcher starts it beside the roles (on the recorder's core), does
//! not wait for it at the start gate and does not fail the run when it fails: its failure is
//! one line on the launcher's stdout. It ends when the launcher closes its stdin, after the
//! run's last block: its tokens are undeclared and its Zenoh connection closed, so nothing of it stays
//! in the ROS graph, and `ros_timing.json` in the output folder says what it published and
//! heard.
//!
//! Its life:
//!
//! 1. the Zenoh peer: on `ros.listen` / `ros.connect`, no scouting, timestamps on
//!    (as rmw_zenoh's default configuration has them);
//! 2. the iceoryx2 subscriptions to the observer copies of the Truth and the Estimate;
//! 3. a publisher per topic, the subscriber of `<ns>/setpoint`, then the liveliness tokens:
//!    the node's (`NN`), one per publisher (`MP`) and one for the subscription (`MS`);
//! 4. the run: the first block of every round(1/(rate·dt)) ticks of each topic is encoded and
//!    put on its key with its 33-byte attachment;
//! 5. the end (stdin closed): tokens undeclared, connection closed, `ros_timing.json` written.
//!
//! Time: each message's `header.stamp` is the block's simulated time k·dt (tick k of the run,
//! from 0 s): a stamp names its tick, and a message can be matched with the run's record. The
//! attachment's source timestamp is the system time of the send, in ns since the Unix epoch, as
//! rmw_zenoh writes it (`AttachmentData`: what a ROS subscription reports as the message's
//! `source_timestamp` beside its `received_timestamp`).
//!
//! The setpoint (`std_msgs/msg/Float64MultiArray`, `data = [offset, amplitude, period]` of the
//! desired motion) is decoded, checked (finite, each within `control.offset`,
//! `control.amplitude` and `control.period`'s ranges) and handed to the launcher as a line on
//! stdout; the launcher stamps, records and sends it to the controller
//! (`rodloop_shared::setpoint`), and the role follows the stamped setpoints for
//! `<ns>/desired`.

use crate::peer::Peer;
use rodloop_controller::trajectory::{ArcTrajectory, Desired, Retargets};
use rodloop_ros::graph::{self, Distro, EntityKind, Qos, RosType};
use rodloop_ros::msgs::{self, Time};
use rodloop_runtime::process::{self, exit_with, Ended, Lifeline, ProcessArgs};
use rodloop_shared::blocks::{Estimate, Header, Truth, CAPACITY};
use rodloop_shared::config::{Config, RosDistro};
use rodloop_shared::cosserat::{M3, V3};
use rodloop_shared::setpoint::{self, SetpointReceiver};
use rodloop_shared::transport::{self, Observed, TopicName};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// How long the role sleeps when no block is waiting (the observer copies have no wake-up
/// event): at 5 kHz a nap is five ticks, well within an observer's 256-block buffer.
const NAP: Duration = Duration::from_millis(1);

/// How many setpoints wait in the role, received and not yet counted.
const INBOX: usize = 64;

/// The process's whole life: its one error line and exit code at the end.
pub fn main(args: &ProcessArgs) -> ! {
    exit_with("ros", run(args));
}

/// The topics the role publishes, in the order of their entity ids (from 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Out {
    Estimate,
    Truth,
    Desired,
    Tip,
    Errors,
    TipPose,
}

impl Out {
    const ALL: [Out; 6] = [
        Out::Estimate,
        Out::Truth,
        Out::Desired,
        Out::Tip,
        Out::Errors,
        Out::TipPose,
    ];

    fn name(self) -> &'static str {
        match self {
            Out::Estimate => "estimate",
            Out::Truth => "truth",
            Out::Desired => "desired",
            Out::Tip => "tip",
            Out::Errors => "errors",
            Out::TipPose => "tip_pose",
        }
    }

    fn ty(self) -> RosType {
        match self {
            Out::Estimate | Out::Truth | Out::Desired => RosType::POSE_ARRAY,
            Out::Tip => RosType::POINT_STAMPED,
            Out::Errors => RosType::FLOAT64_MULTI_ARRAY,
            Out::TipPose => RosType::POSE_WITH_COVARIANCE_STAMPED,
        }
    }

    /// Whether a run of `config` has this topic: the truth needs Truth blocks, the rest the
    /// tracked state (the estimate, or the truth without an estimator), which every run has.
    fn published(self, config: &Config) -> bool {
        match self {
            Out::Truth => config.services.truth,
            Out::Estimate | Out::TipPose => config.estimator.enabled,
            Out::Desired | Out::Tip | Out::Errors => {
                config.estimator.enabled || config.services.truth
            }
        }
    }
}

/// The frame every position is in: the run's frame, whose origin is the clamped base (node 0);
/// the simulator's base is at the origin with the identity rotation, so it is also the frame
/// `base` of the live view (services/recorder/src/view.rs).
pub const FRAME: &str = "base";

/// The labels of `<ns>/errors`' data, in order (its one dimension): the block's simulated time
/// first (a Float64MultiArray has no header), then the errors.
pub const ERROR_LABELS: &str = "t,e_p,e_R,eps_tip";

/// `<ns>/<name>`: the fully-qualified topic.
pub fn topic(namespace: &str, name: &str) -> String {
    match namespace {
        "/" => format!("/{name}"),
        ns => format!("{ns}/{name}"),
    }
}

/// The unit quaternion (x, y, z, w) of the rotation matrix `r`, by Shepperd's method (S. W.
/// Shepperd, "Quaternion from rotation matrix", J. Guidance and Control 1(3), 1978): the
/// largest of the four squared components is found first and the rest divided by it, so no
/// division by a small number occurs.
pub fn quaternion(r: &M3) -> [f64; 4] {
    let (m00, m11, m22) = (r[(0, 0)], r[(1, 1)], r[(2, 2)]);
    let trace = m00 + m11 + m22;
    let q = if trace >= m00.max(m11).max(m22) {
        let s = 2.0 * (1.0 + trace).max(0.0).sqrt();
        [
            (r[(2, 1)] - r[(1, 2)]) / s,
            (r[(0, 2)] - r[(2, 0)]) / s,
            (r[(1, 0)] - r[(0, 1)]) / s,
            0.25 * s,
        ]
    } else if m00 >= m11 && m00 >= m22 {
        let s = 2.0 * (1.0 + m00 - m11 - m22).max(0.0).sqrt();
        [
            0.25 * s,
            (r[(0, 1)] + r[(1, 0)]) / s,
            (r[(0, 2)] + r[(2, 0)]) / s,
            (r[(2, 1)] - r[(1, 2)]) / s,
        ]
    } else if m11 >= m22 {
        let s = 2.0 * (1.0 - m00 + m11 - m22).max(0.0).sqrt();
        [
            (r[(0, 1)] + r[(1, 0)]) / s,
            0.25 * s,
            (r[(1, 2)] + r[(2, 1)]) / s,
            (r[(0, 2)] - r[(2, 0)]) / s,
        ]
    } else {
        let s = 2.0 * (1.0 - m00 - m11 + m22).max(0.0).sqrt();
        [
            (r[(0, 2)] + r[(2, 0)]) / s,
            (r[(1, 2)] + r[(2, 1)]) / s,
            0.25 * s,
            (r[(1, 0)] - r[(0, 1)]) / s,
        ]
    };
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    q.map(|x| x / n)
}

/// A node's pose in a block's columns: its position and its rotation (row-major: entry k is
/// row k/3, column k%3, docs/driver.md).
fn node_pose(p: &[[f64; CAPACITY]; 3], r: &[[f64; CAPACITY]; 9], i: usize) -> (V3, M3) {
    (
        V3::new(p[0][i], p[1][i], p[2][i]),
        M3::from_fn(|a, b| r[3 * a + b][i]),
    )
}

/// Node i's 6 × 6 pose covariance as `PoseWithCovariance` orders it, row-major over (x, y, z,
/// rotation about X, Y, Z of the frame): the position block is the Estimate's `p_cov`; the
/// rotation block is the body-frame error's `r_cov` turned into the frame's axes, R̂ Σ_η R̂ᵀ
/// (R̂ exp(δη^) = exp((R̂δη)^) R̂: the fixed-axis rotation error is δθ = R̂ δη); the cross terms
/// are 0 (the block carries the two 3 × 3 blocks only).
pub fn tip_covariance(e: &Estimate, i: usize, r: &M3) -> [f64; 36] {
    let (p, eta) = e.covariance(i);
    let theta = r * eta * r.transpose();
    let mut out = [0.0; 36];
    for a in 0..3 {
        for b in 0..3 {
            out[6 * a + b] = p[(a, b)];
            out[6 * (a + 3) + b + 3] = theta[(a, b)];
        }
    }
    out
}

/// A block's nodes as PoseArray poses.
fn poses<'a>(
    p: &'a [[f64; CAPACITY]; 3],
    r: &'a [[f64; CAPACITY]; 9],
    nodes: usize,
) -> impl Iterator<Item = ([f64; 3], [f64; 4])> + 'a {
    (0..nodes).map(move |i| {
        let (x, m) = node_pose(p, r, i);
        ([x.x, x.y, x.z], quaternion(&m))
    })
}

/// What the role heard on `<ns>/setpoint`, for `ros_timing.json`.
#[derive(Default)]
struct Setpoints {
    received: u64,
    accepted: u64,
    rejected: u64,
    /// Accepted and not handed to the launcher (its end of the pipe gone).
    unsent: u64,
    last: Option<[f64; 3]>,
    last_refusal: Option<String>,
}

impl Setpoints {
    fn hear(&mut self, payload: &[u8]) {
        self.received += 1;
        let checked = msgs::decode_float64_multi_array(payload)
            .map_err(|e| format!("not a std_msgs/msg/Float64MultiArray: {e}"))
            .and_then(|m| setpoint::check(&m.data).map_err(|e| e.to_string()));
        match checked {
            Ok(v) => {
                self.accepted += 1;
                self.last = Some(v);
                // the launcher stamps it with the tick it applies from, records it and hands it
                // to the controller (`rodloop_shared::setpoint`): one line on stdout, each
                // value as the shortest decimal that reads back to its bits
                let mut out = std::io::stdout().lock();
                let line = format!("setpoint {} {} {}\n", v[0], v[1], v[2]);
                if std::io::Write::write_all(&mut out, line.as_bytes())
                    .and_then(|()| std::io::Write::flush(&mut out))
                    .is_err()
                {
                    self.unsent += 1;
                }
            }
            Err(e) => {
                self.rejected += 1;
                self.last_refusal = Some(e);
            }
        }
    }
}

/// A topic's publisher and what it has sent.
struct Publication {
    out: Out,
    publisher: zenoh::pubsub::Publisher<'static>,
    gid: [u8; 16],
    seq: i64,
    /// The window (tick / every) of the last block published, so that the first block of each
    /// later window goes.
    window: Option<u64>,
    first_tick: Option<u64>,
    last_tick: Option<u64>,
    failed: u64,
}

impl Publication {
    /// Whether the block of `tick` is the first of its window: it is published.
    fn due(&self, tick: u64, every: u64) -> bool {
        due(self.window, tick, every)
    }

    fn put(&mut self, payload: &[u8], tick: u64, every: u64) {
        self.seq += 1;
        let attachment = graph::attachment(self.seq, wall_ns(), self.gid);
        match self
            .publisher
            .put(payload)
            .attachment(&attachment[..])
            .wait()
        {
            Ok(()) => {}
            Err(_) => self.failed += 1,
        }
        self.window = Some(tick / every);
        self.first_tick.get_or_insert(tick);
        self.last_tick = Some(tick);
    }
}

/// Whether the block of `tick` opens a later window of `every` ticks than `window`, the last
/// published one's (the first block of each window goes, whichever ticks reach the role).
fn due(window: Option<u64>, tick: u64, every: u64) -> bool {
    window.is_none_or(|w| tick / every > w)
}

/// The system time, ns since the Unix epoch (the attachment's source timestamp).
fn wall_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos().min(i64::MAX as u128) as i64)
}

/// The simulated time of a block, ns (its stamp).
fn sim_ns(h: &Header) -> i64 {
    (h.time * 1e9).round() as i64
}

/// Zenoh's configuration for the role: rmw_zenoh's defaults where they matter
/// (`DEFAULT_RMW_ZENOH_SESSION_CONFIG.json5`: peer mode, timestamps on, QoS on, shared memory
/// off) with `[ros]`'s endpoints and no scouting (multicast scouting would join any Zenoh
/// peer of the network).
pub fn zenoh_config(config: &Config) -> Result<zenoh::Config, crate::peer::LinkError> {
    let r = &config.ros;
    let json = crate::peer::endpoints;
    let settings: [(&str, String); 7] = [
        ("mode", "\"peer\"".into()),
        ("listen/endpoints", json(&r.listen)),
        ("connect/endpoints", json(&r.connect)),
        // a router started after the role is still reached: every 100 ms, then every 1 s
        (
            "connect/retry",
            "{period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2}".into(),
        ),
        ("scouting/multicast/enabled", "false".into()),
        ("timestamping/enabled", "true".into()),
        ("transport/shared_memory/enabled", "false".into()),
    ];
    crate::peer::configured("ros role", &settings)
}

fn zerr(what: String) -> impl FnOnce(zenoh::Error) -> Ended {
    move |e| Ended::Failed(format!("{what}: {e}"))
}

/// The observer copy of one topic, subscribed to.
type ObserverSub<B> = iceoryx2::port::subscriber::Subscriber<transport::Ipc, B, ()>;

fn observe<B: rodloop_shared::blocks::Block + std::fmt::Debug>(
    node: &iceoryx2::node::Node<transport::Ipc>,
    topic: TopicName,
) -> Result<ObserverSub<B>, Ended> {
    let name = Observed::<B>::service_name(topic);
    let service_name: iceoryx2::prelude::ServiceName = name
        .as_str()
        .try_into()
        .map_err(|e| Ended::Failed(format!("service name `{name}`: {e:?}")))?;
    let service = node
        .service_builder(&service_name)
        .publish_subscribe::<B>()
        .open()
        .map_err(|e| Ended::Failed(format!("cannot open `{name}`: {e:?}")))?;
    service
        .subscriber_builder()
        .create()
        .map_err(|e| Ended::Failed(format!("cannot subscribe to `{name}`: {e:?}")))
}

fn run(args: &ProcessArgs) -> Result<(), Ended> {
    Lifeline::start();
    let config = args.load()?;
    // off the critical core (the launcher gives it the recorder's), at the ordinary priority
    process::pin(args.core);
    let domain = args.domain()?;
    let began = Instant::now();
    let net = crate::peer::open_with(
        "ros role",
        zenoh_config(&config).map_err(|e| Ended::Failed(e.to_string()))?,
        &config.ros.listen,
        &config.ros.connect,
    )
    .map_err(|e| Ended::Failed(e.to_string()))?;
    let result = serve(&config, &domain, &net);
    // nothing of the role stays in the ROS graph: its tokens went with `serve`'s end, and the
    // closing tells its peers at once
    let _ = net.close().wait();
    let (report, ended) = match result {
        Ok(report) => (report, Ok(())),
        Err((report, e)) => (report, Err(e)),
    };
    let mut report = report;
    report["seconds"] = serde_json::json!(began.elapsed().as_secs_f64());
    let _ = process::write_report(&args.out, "ros_timing.json", &report);
    ended
}

type Served = Result<serde_json::Value, (serde_json::Value, Ended)>;

/// The role's graph (publishers, the subscription, the tokens), its run and its report. Long
/// because the tokens must be declared after every publisher and the subscription exist, and
/// undeclared before the report: one body keeps that order in view.
fn serve(config: &Config, domain: &transport::Domain, net: &Peer) -> Served {
    let r = &config.ros;
    let distro = match r.distro {
        RosDistro::Jazzy => Distro::Jazzy,
        RosDistro::Humble => Distro::Humble,
    };
    let every = ((1.0 / (r.rate_hz * config.sim.dt)).round() as u64).max(1);
    let empty = |e: Ended| (serde_json::json!({ "error": ended_line(&e) }), e);
    let node = transport::node(domain, "ros").map_err(|e| empty(e.into()))?;
    let lifeline = Lifeline::new(&node);
    let estimates = config
        .estimator
        .enabled
        .then(|| observe::<Estimate>(&node, TopicName::Estimate))
        .transpose()
        .map_err(empty)?;
    let truths = config
        .services
        .truth
        .then(|| observe::<Truth>(&node, TopicName::Truth))
        .transpose()
        .map_err(empty)?;
    let zid = net.zid().to_string();
    let (ns, name) = (r.namespace.as_str(), r.node.as_str());
    let named = |e: graph::NameError| empty(Ended::Failed(e.to_string()));
    let mut tokens = vec![graph::node_token(r.domain_id, &zid, 0, ns, name).map_err(named)?];
    let mut pubs = Vec::new();
    let mut entity = 0;
    for out in Out::ALL.into_iter().filter(|o| o.published(config)) {
        entity += 1;
        let fq = topic(ns, out.name());
        let token = graph::entity_token(
            EntityKind::Publisher,
            r.domain_id,
            &zid,
            0,
            entity,
            ns,
            name,
            &fq,
            out.ty(),
            distro,
            &Qos::best_effort(1),
        )
        .map_err(named)?;
        let key = graph::data_key(r.domain_id, &fq, out.ty(), distro).map_err(named)?;
        let publisher = net
            .declare_publisher(key)
            // a ROS subscriber that cannot keep up loses samples; the role never waits
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(|e| empty(zerr(format!("cannot publish {fq}"))(e)))?;
        pubs.push(Publication {
            out,
            publisher,
            gid: graph::gid(&token),
            seq: 0,
            window: None,
            first_tick: None,
            last_tick: None,
            failed: 0,
        });
        tokens.push(token);
    }
    entity += 1;
    let setpoint_topic = topic(ns, "setpoint");
    let (tx, heard) = mpsc::sync_channel::<Vec<u8>>(INBOX);
    let _setpoints = net
        .declare_subscriber(
            graph::data_key(
                r.domain_id,
                &setpoint_topic,
                RosType::FLOAT64_MULTI_ARRAY,
                distro,
            )
            .map_err(named)?,
        )
        .callback(move |sample| {
            // a full inbox loses the setpoint (and the role counts what it took)
            let _ = tx.try_send(sample.payload().to_bytes().into_owned());
        })
        .wait()
        .map_err(|e| empty(zerr(format!("cannot subscribe to {setpoint_topic}"))(e)))?;
    tokens.push(
        graph::entity_token(
            EntityKind::Subscription,
            r.domain_id,
            &zid,
            0,
            entity,
            ns,
            name,
            &setpoint_topic,
            RosType::FLOAT64_MULTI_ARRAY,
            distro,
            &Qos::reliable(1),
        )
        .map_err(named)?,
    );
    // the graph sees the node once every publisher and the subscriber exist
    let mut declared = Vec::new();
    for t in &tokens {
        let token = net
            .liveliness()
            .declare_token(t.as_str())
            .wait()
            .map_err(|e| empty(zerr(format!("cannot declare the token {t}"))(e)))?;
        declared.push(token);
    }
    let mut setpoints = Setpoints::default();
    let mut state = Arm::new(config);
    // the setpoints as the launcher stamped them (none when the service is not there)
    let stamped = SetpointReceiver::open(&node).ok();
    let ended = follow(
        &lifeline,
        stamped.as_ref(),
        estimates.as_ref(),
        truths.as_ref(),
        &heard,
        &mut setpoints,
        &mut state,
        &mut pubs,
        every,
    );
    for token in declared {
        let _ = token.undeclare().wait();
    }
    let report = serde_json::json!({
        "node": format!("{}/{}", ns.trim_end_matches('/'), name),
        "distro": distro.name(),
        "domain_id": r.domain_id,
        "rate_hz": r.rate_hz,
        "every_ticks": every,
        "header_stamp": "simulated time k·dt",
        "tokens": tokens,
        "topics": pubs.iter().map(|p| serde_json::json!({
            "topic": topic(ns, p.out.name()),
            "type": p.out.ty().ros_name(),
            "published": p.seq,
            "failed": p.failed,
            "first_tick": p.first_tick,
            "last_tick": p.last_tick,
        })).collect::<Vec<_>>(),
        "error_labels": ERROR_LABELS.split(',').collect::<Vec<_>>(),
        "setpoint": {
            "topic": setpoint_topic,
            "received": setpoints.received,
            "accepted": setpoints.accepted,
            "rejected": setpoints.rejected,
            "last": setpoints.last,
            "last_refusal": setpoints.last_refusal,
            "unsent": setpoints.unsent,
            "drives_the_arm": config.control.enabled && config.runs_here(rodloop_shared::config::Role::Controller),
        },
        "blocks_seen": { "estimate": state.seen[0], "truth": state.seen[1] },
    });
    match ended {
        Ok(()) => Ok(report),
        Err(e) => Err((report, e)),
    }
}

fn ended_line(e: &Ended) -> String {
    match e {
        Ended::Failed(s) | Ended::Stopped(s) | Ended::BadBlock(_, s) => s.clone(),
    }
}

/// What the role keeps between blocks: the message buffer, the desired arm's arclengths and
/// states, the last published truth tips by tick (for the estimate's tip error).
struct Arm {
    tr: ArcTrajectory,
    estimating: bool,
    buf: Vec<u8>,
    s: Vec<f64>,
    desired: Vec<Desired>,
    /// The tips of the last 64 truths, by tick (the truth of a tick comes before its estimate;
    /// an estimate whose truth is no longer here has no tip error: NaN).
    truth_tips: [(u64, V3); 64],
    next_tip: usize,
    /// The tick of the last truth taken.
    last_truth: Option<u64>,
    /// Blocks taken: estimates, truths.
    seen: [u64; 2],
    /// The setpoints the launcher stamped, not yet in `tr`.
    retargets: Retargets,
    dt: f64,
}

impl Arm {
    fn new(config: &Config) -> Arm {
        let tr = rodloop_controller::role::trajectory(&config.model_config());
        Arm {
            tr,
            estimating: config.estimator.enabled,
            buf: Vec::with_capacity(64 * 1024),
            s: vec![0.0; CAPACITY],
            desired: vec![tr.at(0.0, 0.0); CAPACITY],
            truth_tips: [(u64::MAX, V3::zeros()); 64],
            next_tip: 0,
            last_truth: None,
            seen: [0; 2],
            retargets: Retargets::default(),
            dt: config.sim.dt,
        }
    }

    fn publish_poses(
        &mut self,
        publication: &mut Publication,
        h: &Header,
        p: &[[f64; CAPACITY]; 3],
        r: &[[f64; CAPACITY]; 9],
        every: u64,
    ) {
        let n = (h.nodes as usize).min(CAPACITY);
        let stamp = Time::from_nanos(sim_ns(h));
        if msgs::pose_array(&mut self.buf, stamp, FRAME, poses(p, r, n)).is_ok() {
            publication.put(&self.buf, h.tick, every);
        }
    }

    /// The tracked state's block (the estimate, or the truth without an estimator): the tip,
    /// the desired arm on its grid, the errors.
    fn tracked(
        &mut self,
        pubs: &mut [Publication],
        h: &Header,
        p: &[[f64; CAPACITY]; 3],
        r: &[[f64; CAPACITY]; 9],
        every: u64,
    ) {
        let n = (h.nodes as usize).clamp(1, CAPACITY);
        let stamp = Time::from_nanos(sim_ns(h));
        let t = h.time;
        for (i, s) in self.s[..n].iter_mut().enumerate() {
            *s = i as f64 * h.ds;
        }
        let mut desired_done = false;
        for publication in pubs.iter_mut() {
            if !publication.due(h.tick, every) {
                continue;
            }
            match publication.out {
                Out::Tip => {
                    let (tip, _) = node_pose(p, r, n - 1);
                    if msgs::point_stamped(&mut self.buf, stamp, FRAME, [tip.x, tip.y, tip.z])
                        .is_ok()
                    {
                        publication.put(&self.buf, h.tick, every);
                    }
                }
                Out::Desired | Out::Errors => {
                    if !desired_done {
                        // the motion as the controller follows it: the stamped setpoints from
                        // their ticks on (one the role saw late goes in at once)
                        self.retargets.catch_up(&mut self.tr, t);
                        self.tr.at_all(&self.s[..n], t, &mut self.desired[..n]);
                        desired_done = true;
                    }
                    if publication.out == Out::Desired {
                        let d = &self.desired[..n];
                        let poses = d.iter().map(|d| ([d.p.x, d.p.y, d.p.z], quaternion(&d.r)));
                        if msgs::pose_array(&mut self.buf, stamp, FRAME, poses).is_ok() {
                            publication.put(&self.buf, h.tick, every);
                        }
                        continue;
                    }
                    let (mut e_p, mut e_r) = (0.0f64, 0.0f64);
                    for (i, d) in self.desired[..n].iter().enumerate() {
                        let (x, m) = node_pose(p, r, i);
                        e_p = e_p.max((x - d.p).norm());
                        e_r = e_r.max(rodloop_shared::so3::angle(&(d.r.transpose() * m)));
                    }
                    let (tip, _) = node_pose(p, r, n - 1);
                    let eps_tip = match self.estimating {
                        true => self
                            .truth_tips
                            .iter()
                            .find(|(k, _)| *k == h.tick)
                            .map_or(f64::NAN, |(_, truth)| (tip - truth).norm()),
                        false => f64::NAN,
                    };
                    let data = [t, e_p, e_r, eps_tip];
                    if msgs::float64_multi_array(&mut self.buf, &[(ERROR_LABELS, 4, 4)], 0, &data)
                        .is_ok()
                    {
                        publication.put(&self.buf, h.tick, every);
                    }
                }
                Out::Estimate | Out::Truth | Out::TipPose => {}
            }
        }
    }

    fn estimate(&mut self, pubs: &mut [Publication], e: &Estimate, every: u64) {
        self.seen[0] += 1;
        let h = &e.header;
        if let Some(publication) = pubs
            .iter_mut()
            .find(|p| p.out == Out::Estimate && p.due(h.tick, every))
        {
            self.publish_poses(publication, h, &e.p, &e.r, every);
        }
        if let Some(publication) = pubs
            .iter_mut()
            .find(|p| p.out == Out::TipPose && p.due(h.tick, every))
        {
            let n = (h.nodes as usize).clamp(1, CAPACITY);
            let (tip, r) = node_pose(&e.p, &e.r, n - 1);
            let covariance = tip_covariance(e, n - 1, &r);
            let stamp = Time::from_nanos(sim_ns(h));
            let pose = ([tip.x, tip.y, tip.z], quaternion(&r));
            if msgs::pose_with_covariance_stamped(&mut self.buf, stamp, FRAME, pose, &covariance)
                .is_ok()
            {
                publication.put(&self.buf, h.tick, every);
            }
        }
        self.tracked(pubs, h, &e.p, &e.r, every);
    }

    fn truth(&mut self, pubs: &mut [Publication], t: &Truth, every: u64) {
        self.seen[1] += 1;
        let h = &t.header;
        let n = (h.nodes as usize).clamp(1, CAPACITY);
        let (tip, _) = node_pose(&t.p, &t.r, n - 1);
        self.truth_tips[self.next_tip] = (h.tick, tip);
        self.last_truth = Some(h.tick);
        self.next_tip = (self.next_tip + 1) % self.truth_tips.len();
        if let Some(publication) = pubs
            .iter_mut()
            .find(|p| p.out == Out::Truth && p.due(h.tick, every))
        {
            self.publish_poses(publication, h, &t.p, &t.r, every);
        }
        if !self.estimating {
            self.tracked(pubs, h, &t.p, &t.r, every);
        }
    }
}

/// The run, until the launcher closes the role's stdin: each observed block taken (truths
/// first: a tick's truth is offered before its estimate), the setpoints counted.
#[allow(clippy::too_many_arguments)]
fn follow(
    lifeline: &Lifeline,
    stamped: Option<&SetpointReceiver>,
    estimates: Option<&ObserverSub<Estimate>>,
    truths: Option<&ObserverSub<Truth>>,
    heard: &mpsc::Receiver<Vec<u8>>,
    setpoints: &mut Setpoints,
    arm: &mut Arm,
    pubs: &mut [Publication],
    every: u64,
) -> Result<(), Ended> {
    loop {
        // the launcher closes stdin after the run's last block: what came before is published
        let ending = lifeline.quick();
        let mut took = false;
        if let Some(r) = stamped {
            while let Ok(Some(s)) = r.try_next() {
                let at = rodloop_controller::trajectory::switch_time(s.tick, arm.dt);
                // more than the queue holds at once: the oldest is already the motion
                let _ = arm.retargets.push(at, s.values);
            }
        }
        let drain_truths = |arm: &mut Arm, pubs: &mut [Publication]| {
            let mut took = false;
            if let Some(sub) = truths {
                while let Ok(Some(sample)) = sub.receive() {
                    arm.truth(pubs, &sample, every);
                    took = true;
                }
            }
            took
        };
        took |= drain_truths(arm, pubs);
        if let Some(sub) = estimates {
            while let Ok(Some(sample)) = sub.receive() {
                // a tick's truth is offered before its estimate: it is there to be taken
                if arm.last_truth.is_none_or(|k| k < sample.header.tick) {
                    drain_truths(arm, pubs);
                }
                arm.estimate(pubs, &sample, every);
                took = true;
            }
        }
        while let Ok(payload) = heard.try_recv() {
            setpoints.hear(&payload);
        }
        if ending.is_some() {
            return Ok(());
        }
        if !took {
            std::thread::sleep(NAP);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rot(axis: V3, angle: f64) -> M3 {
        rodloop_shared::so3::exp(&(axis.normalize() * angle))
    }

    /// The quaternion's rotation matrix (the standard formula, e.g. Shuster, "A survey of
    /// attitude representations", 1993, eq. 158, for a rotation of vectors) is the matrix.
    #[test]
    fn the_quaternion_is_the_rotations() {
        let cases = [
            M3::identity(),
            rot(V3::new(1.0, 0.0, 0.0), std::f64::consts::PI),
            rot(V3::new(0.0, 1.0, 0.0), 3.0),
            rot(V3::new(0.0, 0.0, 1.0), -3.1),
            rot(V3::new(1.0, 2.0, -3.0), 0.7),
            rot(V3::new(-1.0, 0.5, 0.2), 2.9),
        ];
        for m in cases {
            let [x, y, z, w] = quaternion(&m);
            let back = M3::new(
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - z * w),
                2.0 * (x * z + y * w),
                2.0 * (x * y + z * w),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - x * w),
                2.0 * (x * z - y * w),
                2.0 * (y * z + x * w),
                1.0 - 2.0 * (x * x + y * y),
            );
            assert!((back - m).norm() < 1e-12, "{m} gave {back}");
        }
    }

    #[test]
    fn topics_are_under_the_namespace() {
        assert_eq!(topic("/rodloop", "estimate"), "/rodloop/estimate");
        assert_eq!(topic("/", "tip"), "/tip");
    }

    #[test]
    fn a_publication_takes_the_first_block_of_each_window() {
        assert!(due(None, 7, 50));
        assert!(!due(Some(0), 49, 50));
        assert!(due(Some(0), 50, 50));
        assert!(due(Some(0), 130, 50));
        assert!(!due(Some(2), 149, 50));
        assert!(due(Some(2), 150, 50));
        assert!(due(Some(5), 6, 1));
    }
}
