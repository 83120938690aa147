//! The wire contract: the four fixed-size blocks that plant (or any driver), estimator and
//! controller exchange each tick (docs/architecture.md). `#[repr(C)]`, `Copy`, plain arrays
//! only, so iceoryx2 can hand them across processes without copying; the columns mirror
//! [`RodState`]'s structure of arrays (R entry k is row k/3, column k%3), sized for the largest
//! grid the configuration accepts. Each block carries a [`Header`] that names its tick, time,
//! node count and layout, so a peer built for another grid or another version is refused instead
//! of misread.

use crate::config::{Config, MAX_NODES};
use crate::cosserat::{AppliedLoads, M3, V3};
use crate::rod_state::RodState;
use iceoryx2::prelude::ZeroCopySend;

/// Columns are sized for the largest grid; a run uses the first `header.nodes` entries and the
/// rest stay zero.
pub const CAPACITY: usize = MAX_NODES;

/// Bumped whenever a block's fields change meaning or order (also part of each type name): a
/// peer of another version is refused ([`Layout::check`]).
pub const VERSION: u32 = 3;

pub type Column = [f64; CAPACITY];

/// Why a block is not one this run can act on.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BlockError {
    /// Another version of the contract ([`VERSION`]).
    #[error("{what} block of version {theirs}, this build reads version {VERSION}")]
    Version { what: &'static str, theirs: u32 },
    /// Another grid (node count, spacing, markers): the two layouts described.
    #[error("{what} block of {theirs}; this run's is {ours}")]
    Grid {
        what: &'static str,
        theirs: String,
        ours: String,
    },
    /// The block of another tick than the one due.
    #[error("{what} block of tick {got} where tick {due} was due: protocol error")]
    Tick {
        what: &'static str,
        got: u64,
        due: u64,
    },
    /// An encoding shorter than its header.
    #[error("a block of {len} bytes is cut short")]
    Short { len: usize },
    /// An encoding whose length does not match the grid its header names.
    #[error("a block of {len} bytes does not hold {nodes} nodes of {columns} columns")]
    Size {
        len: usize,
        nodes: usize,
        columns: usize,
    },
    /// A time that is not a finite number.
    #[error("the time is {0}")]
    Time(f64),
    /// An entry of the used grid that is not a finite number: "y[1] of node 3 is NaN".
    #[error("{field}[{column}] of node {node} is {value}")]
    NotFinite {
        field: &'static str,
        column: usize,
        node: usize,
        value: f64,
    },
}

/// What every block starts with.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("rodloop::Header::v3")]
pub struct Header {
    /// The tick this block is published in (k; its time is k·dt).
    pub tick: u64,
    /// The tick its content describes: a sensor frame's capture tick (its tick minus the
    /// sensor's latency); `tick` for every other block.
    pub capture: u64,
    /// k·dt, s.
    pub time: f64,
    /// Entries of the block's grid: its nodes, base included (Truth: the plant's grid;
    /// Estimate and Command: the estimator's), or its markers (Measurement).
    pub nodes: u32,
    /// [`VERSION`].
    pub version: u32,
    /// [`Layout`]'s hash of the block's grid: node count and spacing (or the markers'
    /// arclengths), capacity, version and block sizes.
    pub layout: u64,
    /// Node spacing of the grid, m (0 for Measurement, whose entries are markers).
    pub ds: f64,
}

/// Noisy positions of the sensor's markers in one frame (what a camera gives), m; `s` holds
/// each marker's arclength on the arm, m (one column). Published only in the tick a frame
/// arrives.
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[type_name("rodloop::Measurement::v3")]
pub struct Measurement {
    pub header: Header,
    pub s: [Column; 1],
    pub y: [Column; 3],
}

/// One IMU frame (what an inertial unit on the arm gives): per IMU its arclength `s` (m, one
/// column), its gyro's angular velocity `w` (rad/s) and its accelerometer's specific force `f`
/// (m/s², the contact force per mass, Rᵀ(a − g)), both in the section's body frame; the header
/// names the IMUs (nodes: their count) and the capture tick. Published in the tick a sample
/// arrives, at `sensor.imu_rate_hz`, as late as the marker frames (docs/driver.md).
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[type_name("rodloop::Imu::v3")]
pub struct Imu {
    pub header: Header,
    pub s: [Column; 1],
    pub w: [Column; 3],
    pub f: [Column; 3],
}

/// The simulator's true state on the plant's grid (for evaluation only; a hardware driver
/// does not publish it).
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[type_name("rodloop::Truth::v3")]
pub struct Truth {
    pub header: Header,
    pub p: [Column; 3],
    pub r: [Column; 9],
    pub v: [Column; 3],
    pub w: [Column; 3],
}

/// The estimate x̂_k on the estimator's grid after the update at tick k, with its edge strains
/// q̂ = R̂ᵀp̂_s and û = (R̂ᵀR̂_s)^∨ (entry j belongs to the edge from node j to j + 1).
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[type_name("rodloop::Estimate::v3")]
pub struct Estimate {
    pub header: Header,
    pub p: [Column; 3],
    pub r: [Column; 9],
    pub v: [Column; 3],
    pub w: [Column; 3],
    pub q: [Column; 3],
    pub u: [Column; 3],
    /// The material of the model behind the estimate at each node, as factors of
    /// `estimator.rod`'s: its bending stiffness (E·J about the two bending axes) and its
    /// density. 1 where the filter does not estimate them (`estimator.material = "fixed"`); the
    /// filter's factors are uniform along the arm.
    pub material: [Column; 2],
    /// The filter's uncertainty at each node: the 3 × 3 posterior covariance of the position
    /// error δp (m²) and of the rotation error δη (rad², the body-frame error R̂ exp(δη^) of
    /// the estimate's R̂), as their 6 unique entries in the order xx, yy, zz, xy, xz, yz (the
    /// variances first: their square roots are the standard deviations along the world axes,
    /// resp. the body axes). Zero at the clamped base. It is the posterior the filter runs on
    /// at the tick its covariance reached ([`Estimate::set_covariance`]): the estimate's own
    /// with the covariance inline (`estimator.gain_delay = 0`), else that of refresh
    /// ⌊(k + 1 − d)/k_g⌋·k_g − k_g for gain delay d and a gain every k_g ticks (the frames'
    /// interval when they come less often), d + k_g − 1 to d + 2k_g − 2 ticks before k (10 to
    /// 19 with the defaults d = 1, k_g = 10), the prior P₀ before that (docs/driver.md).
    ///
    /// Why the entries and not standard deviations and principal axes: a 3 × 3 covariance has
    /// 6 degrees of freedom either way (3 deviations and a rotation of 3; a single principal
    /// axis drops the other two's orientation), so the eigen-form is no smaller, and the
    /// entries are exact, linear in P (a NEES, a Mahalanobis gate or a ROS covariance array
    /// takes them as they are) and cost no eigen-decomposition per node and tick. 12 columns:
    /// the encoding at 81 nodes grows from 16 896 to 24 672 bytes, the shared-memory block
    /// from 33 536 to 48 992 bytes.
    pub p_cov: [Column; 6],
    /// The rotation error's covariance, as [`Estimate::p_cov`] (rad²).
    pub r_cov: [Column; 6],
}

/// The distributed control force f (N/m) and moment l (N·m/m) at the nodes of the estimator's
/// grid (header: nodes, ds) over tick k, as a first order hold: f(τ) = f + ḟτ for τ in
/// [0, dt) (docs/decisions/0013-first-order-hold-commands.md). Densities, piecewise linear in s between the nodes: a
/// driver on another grid maps them onto its nodes ([`crate::grids::LoadMap`]).
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[type_name("rodloop::Command::v3")]
pub struct Command {
    pub header: Header,
    pub f: [Column; 3],
    pub l: [Column; 3],
    pub f_rate: [Column; 3],
    pub l_rate: [Column; 3],
}

/// The layout hash of a grid: the version, the entry count, what places the entries (the node
/// spacing bits, or each marker's arclength bits), the capacity and every block's size. Two
/// peers agree on it exactly when they can read each other's blocks of that grid.
fn layout_hash(nodes: usize, places: &[f64]) -> u64 {
    let mut h = blake3::Hasher::new();
    h.update(b"rodloop blocks");
    for x in [
        VERSION as u64,
        nodes as u64,
        CAPACITY as u64,
        size_of::<Header>() as u64,
        size_of::<Measurement>() as u64,
        size_of::<Truth>() as u64,
        size_of::<Estimate>() as u64,
        size_of::<Command>() as u64,
    ] {
        h.update(&x.to_le_bytes());
    }
    for x in places {
        h.update(&x.to_bits().to_le_bytes());
    }
    let bytes = h.finalize();
    let mut first = [0u8; 8];
    first.copy_from_slice(&bytes.as_bytes()[..8]);
    u64::from_le_bytes(first)
}

/// The grid a block is on, as the blocks see it: a node grid (count and spacing) or a set of
/// markers, and its layout hash, computed once (a peer holds one per topic and stamps and
/// checks every block with it, with no hashing per tick).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Layout {
    nodes: usize,
    ds: f64,
    hash: u64,
}

impl Layout {
    /// The grid of `nodes` nodes spaced `ds` apart.
    pub fn grid(nodes: usize, ds: f64) -> Layout {
        Layout {
            nodes,
            ds,
            hash: layout_hash(nodes, &[ds]),
        }
    }

    /// The markers at arclengths `s`.
    pub fn markers(s: &[f64]) -> Layout {
        Layout {
            nodes: s.len(),
            ds: 0.0,
            hash: layout_hash(s.len(), s),
        }
    }

    /// The plant's grid (`rod.*`): Truth.
    pub fn plant(config: &Config) -> Layout {
        let r = &config.rod;
        Layout::grid(r.nodes, r.length / (r.nodes as f64 - 1.0))
    }

    /// The estimator's grid (`estimator.*`): Estimate and Command.
    pub fn model(config: &Config) -> Layout {
        let n = config.estimator.nodes;
        Layout::grid(n, config.estimator.rod.length / (n as f64 - 1.0))
    }

    /// The IMUs at arclengths `s` (`sensor.imus`): Imu. Its hash is of its own kind, so that
    /// IMUs and markers at the same arclengths are not one layout.
    pub fn imus(s: &[f64]) -> Layout {
        let mut places = Vec::with_capacity(s.len() + 1);
        // a place no marker has (arclengths are positive): the IMUs' tag
        places.push(-1.0);
        places.extend_from_slice(s);
        let mut hash = layout_hash(s.len(), &places);
        hash ^= size_of::<Imu>() as u64;
        Layout {
            nodes: s.len(),
            ds: 0.0,
            hash,
        }
    }

    /// The configured IMUs (`sensor.imus`): Imu.
    pub fn imu(config: &Config) -> Layout {
        Layout::imus(&config.sensor.imus)
    }

    /// The sensor's markers (`sensor.markers`): Measurement.
    pub fn sensor(config: &Config) -> Layout {
        Layout::markers(&config.marker_arclengths())
    }

    pub fn nodes(&self) -> usize {
        self.nodes
    }

    pub fn ds(&self) -> f64 {
        self.ds
    }

    pub fn hash(&self) -> u64 {
        self.hash
    }

    /// What a peer expects of a topic on this grid (its contract attribute, and messages).
    pub fn describe(&self) -> String {
        match self.ds {
            0.0 => format!(
                "block version {VERSION}, {} markers, layout {:016x}",
                self.nodes, self.hash
            ),
            ds => format!(
                "block version {VERSION}, {} nodes {ds} m apart, layout {:016x}",
                self.nodes, self.hash
            ),
        }
    }

    /// The header of tick `tick` (time tick·dt) whose content is of tick `tick`.
    pub fn header(&self, tick: u64, dt: f64) -> Header {
        self.header_of(tick, tick, dt)
    }

    /// The header of tick `tick` whose content was captured at tick `capture`.
    pub fn header_of(&self, tick: u64, capture: u64, dt: f64) -> Header {
        Header {
            tick,
            capture,
            time: tick as f64 * dt,
            nodes: self.nodes as u32,
            version: VERSION,
            layout: self.hash,
            ds: self.ds,
        }
    }

    /// Whether `header` fits this grid and is the block of tick `tick`: `Err` says what
    /// differs.
    pub fn check(&self, header: &Header, what: &'static str, tick: u64) -> Result<(), BlockError> {
        if header.version != VERSION {
            return Err(BlockError::Version {
                what,
                theirs: header.version,
            });
        }
        if header.nodes as usize != self.nodes || header.layout != self.hash {
            let theirs = Layout {
                nodes: header.nodes as usize,
                ds: header.ds,
                hash: header.layout,
            };
            return Err(BlockError::Grid {
                what,
                theirs: theirs.describe(),
                ours: self.describe(),
            });
        }
        if header.tick != tick {
            return Err(BlockError::Tick {
                what,
                got: header.tick,
                due: tick,
            });
        }
        Ok(())
    }
}

impl Header {
    /// The grid this header names (for a node grid: its count and spacing).
    pub fn layout(&self) -> Layout {
        Layout {
            nodes: self.nodes as usize,
            ds: self.ds,
            hash: self.layout,
        }
    }

    /// One header on a grid of `nodes` nodes over the default length 0.5 m, for one-off uses
    /// (tests); peers stamp blocks with their [`Layout`].
    pub fn new(tick: u64, dt: f64, nodes: usize) -> Header {
        Layout::grid(nodes, 0.5 / (nodes as f64 - 1.0)).header(tick, dt)
    }
}

/// The columns' used entries from `src`, the rest zero. `tails_zero`: the block was last
/// filled on the same grid (its header says so), by this same code, so its tails are zero
/// already and are not written again (≈ 20 kB a tick for a Truth block of 21 of 161 nodes).
fn put(dst: &mut [Column], src: &[Vec<f64>], tails_zero: bool) {
    for (d, s) in dst.iter_mut().zip(src) {
        d[..s.len()].copy_from_slice(s);
        if !tails_zero {
            d[s.len()..].fill(0.0);
        }
    }
}

/// Whether a block whose header was `old` was filled on the grid of `new`, whose `nodes`
/// entries it is filled with now (see [`put`]).
fn same_grid(old: &Header, new: &Header, nodes: usize) -> bool {
    old.nodes == new.nodes
        && old.layout == new.layout
        && old.version == new.version
        && new.nodes as usize == nodes
}

fn get(dst: &mut [Vec<f64>], src: &[Column]) {
    for (d, s) in dst.iter_mut().zip(src) {
        let n = d.len();
        d.copy_from_slice(&s[..n]);
    }
}

/// The encoded header's length: tick, capture, time, nodes, version, layout, ds.
pub const HEADER_BYTES: usize = 48;

/// Appends the header's encoding ([`Block::encode`]); the used entries per column.
fn encode_header(head: &Header, out: &mut Vec<u8>) -> usize {
    // laid out first and appended at once: an append per field would re-check the capacity
    let mut b = [0u8; HEADER_BYTES];
    b[0..8].copy_from_slice(&head.tick.to_le_bytes());
    b[8..16].copy_from_slice(&head.capture.to_le_bytes());
    b[16..24].copy_from_slice(&head.time.to_le_bytes());
    b[24..28].copy_from_slice(&head.nodes.to_le_bytes());
    b[28..32].copy_from_slice(&head.version.to_le_bytes());
    b[32..40].copy_from_slice(&head.layout.to_le_bytes());
    b[40..48].copy_from_slice(&head.ds.to_le_bytes());
    out.extend_from_slice(&b);
    (head.nodes as usize).min(CAPACITY)
}

/// Appends a column's used entries. A column at a time: on a little-endian machine the used
/// entries' memory is their encoding. A push per entry would re-check the capacity each time,
/// and zero-filling a buffer to store into costs a memset as large; the recorder's encoding
/// is on its hot path (docs/decisions/0009-record-off-the-loop.md).
fn encode_entries(c: &[f64], out: &mut Vec<u8>) {
    if cfg!(target_endian = "little") {
        out.extend_from_slice(bytemuck::cast_slice::<f64, u8>(c));
    } else {
        for x in c {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
}

/// Every block can be zeroed in place (its fields are all numbers, for which zero bits are 0),
/// encoded — its header and the used entries of every column, in wire order, little-endian: what
/// the digest hashes and the run record stores — and decoded again.
pub trait Block: Copy + ZeroCopySend + 'static {
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;
    /// The columns in their wire order.
    fn columns(&self) -> impl Iterator<Item = &Column>;
    fn columns_mut(&mut self) -> impl Iterator<Item = &mut Column>;
    /// The block's column count.
    const COLUMNS: usize;
    /// The node positions the block carries (x, y, z columns), if it carries any.
    fn positions_columns(&self) -> Option<&[Column; 3]>;
    /// `Err` names the first entry of the used grid that is not a finite number (the time
    /// included): "y[1] of node 3 is NaN".
    fn check_finite(&self) -> Result<(), BlockError>;

    /// Appends the encoding to `out`.
    fn encode(&self, out: &mut Vec<u8>) {
        let n = encode_header(self.header(), out);
        out.reserve(8 * n * Self::COLUMNS);
        for c in self.columns() {
            encode_entries(&c[..n], out);
        }
    }

    /// Reads an encoding back into this block (entries past the grid are zeroed, or left as
    /// they are when the block was last filled or decoded on the same grid: zero).
    fn decode(&mut self, bytes: &[u8]) -> Result<(), BlockError> {
        let word = |at: usize, len: usize| -> Result<&[u8], BlockError> {
            bytes
                .get(at..at + len)
                .ok_or(BlockError::Short { len: bytes.len() })
        };
        let u64_at = |at: usize| -> Result<u64, BlockError> {
            let mut b = [0u8; 8];
            b.copy_from_slice(word(at, 8)?);
            Ok(u64::from_le_bytes(b))
        };
        let u32_at = |at: usize| -> Result<u32, BlockError> {
            let mut b = [0u8; 4];
            b.copy_from_slice(word(at, 4)?);
            Ok(u32::from_le_bytes(b))
        };
        let header = Header {
            tick: u64_at(0)?,
            capture: u64_at(8)?,
            time: f64::from_bits(u64_at(16)?),
            nodes: u32_at(24)?,
            version: u32_at(28)?,
            layout: u64_at(32)?,
            ds: f64::from_bits(u64_at(40)?),
        };
        let n = header.nodes as usize;
        if n > CAPACITY || bytes.len() != HEADER_BYTES + 8 * n * Self::COLUMNS {
            return Err(BlockError::Size {
                len: bytes.len(),
                nodes: n,
                columns: Self::COLUMNS,
            });
        }
        // a block last decoded (or filled) on this grid has zero tails already (see `put`):
        // clearing the 161-entry columns each time would be most of a decode
        let tails_zero = same_grid(self.header(), &header, n);
        *self.header_mut() = header;
        let mut at = HEADER_BYTES;
        for c in self.columns_mut() {
            // the length was checked above: every column's bytes are there
            for (x, b) in c[..n].iter_mut().zip(bytes[at..at + 8 * n].chunks_exact(8)) {
                let mut word = [0u8; 8];
                word.copy_from_slice(b);
                *x = f64::from_le_bytes(word);
            }
            at += 8 * n;
            if !tails_zero {
                c[n..].fill(0.0);
            }
        }
        Ok(())
    }
}

macro_rules! block {
    ($t:ty, $count:expr, positions: $pos:expr, $($field:ident),+) => {
        impl Block for $t {
            fn header(&self) -> &Header {
                &self.header
            }
            fn header_mut(&mut self) -> &mut Header {
                &mut self.header
            }
            fn columns(&self) -> impl Iterator<Item = &Column> {
                std::iter::empty()$(.chain(self.$field.iter()))+
            }
            fn columns_mut(&mut self) -> impl Iterator<Item = &mut Column> {
                std::iter::empty()$(.chain(self.$field.iter_mut()))+
            }
            const COLUMNS: usize = $count;
            fn positions_columns(&self) -> Option<&[Column; 3]> {
                let f: fn(&$t) -> Option<&[Column; 3]> = $pos;
                f(self)
            }
            fn check_finite(&self) -> Result<(), BlockError> {
                if !self.header.time.is_finite() {
                    return Err(BlockError::Time(self.header.time));
                }
                let n = (self.header.nodes as usize).min(CAPACITY);
                $(
                    for (j, c) in self.$field.iter().enumerate() {
                        if let Some(i) = c[..n].iter().position(|x| !x.is_finite()) {
                            return Err(BlockError::NotFinite {
                                field: stringify!($field),
                                column: j,
                                node: i,
                                value: c[i],
                            });
                        }
                    }
                )+
                Ok(())
            }
        }
    };
}
block!(Measurement, 4, positions: |b| Some(&b.y), s, y);
block!(Imu, 7, positions: |_| None, s, w, f);
block!(Truth, 18, positions: |b| Some(&b.p), p, r, v, w);
block!(Estimate, 38, positions: |b| Some(&b.p), p, r, v, w, q, u, material, p_cov, r_cov);
block!(Command, 12, positions: |_| None, f, l, f_rate, l_rate);

/// A zeroed block on the heap (the blocks are tens of kB: not for the stack).
pub fn boxed<B: Block>() -> Box<B> {
    let layout = std::alloc::Layout::new::<B>();
    // SAFETY: every block is #[repr(C)] of u64, u32 and f64 fields only, for which the all-zero
    // bit pattern is a valid value (0 and 0.0); the layout has non-zero size.
    unsafe {
        let ptr = std::alloc::alloc_zeroed(layout) as *mut B;
        if ptr.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        Box::from_raw(ptr)
    }
}

impl Imu {
    /// One frame: the IMUs at arclengths `s` reading `w` (gyros) and `f` (accelerometers).
    pub fn fill(&mut self, header: Header, s: &[f64], w: &[V3], f: &[V3]) {
        let tails_zero = same_grid(&self.header, &header, s.len());
        self.header = header;
        self.s[0][..s.len()].copy_from_slice(s);
        if !tails_zero {
            self.s[0][s.len()..].fill(0.0);
        }
        for k in 0..3 {
            for (i, (wi, fi)) in w.iter().zip(f).enumerate() {
                self.w[k][i] = wi[k];
                self.f[k][i] = fi[k];
            }
            if !tails_zero {
                self.w[k][w.len()..].fill(0.0);
                self.f[k][f.len()..].fill(0.0);
            }
        }
    }

    /// The gyros' readings.
    pub fn rates(&self, w: &mut [V3]) {
        for (i, wi) in w.iter_mut().enumerate() {
            *wi = V3::new(self.w[0][i], self.w[1][i], self.w[2][i]);
        }
    }

    /// The accelerometers' readings.
    pub fn specific_forces(&self, f: &mut [V3]) {
        for (i, fi) in f.iter_mut().enumerate() {
            *fi = V3::new(self.f[0][i], self.f[1][i], self.f[2][i]);
        }
    }
}

impl Measurement {
    /// One frame: the markers at arclengths `s` seen at `y`. A block last filled with the
    /// same markers has zero tails already (see [`put`]), and clearing them each frame would
    /// be a 4.5 kB memset a tick at 20 markers.
    pub fn fill(&mut self, header: Header, s: &[f64], y: &[V3]) {
        let tails_zero = y.len() == s.len() && same_grid(&self.header, &header, s.len());
        self.header = header;
        self.s[0][..s.len()].copy_from_slice(s);
        if !tails_zero {
            self.s[0][s.len()..].fill(0.0);
        }
        for k in 0..3 {
            for (i, yi) in y.iter().enumerate() {
                self.y[k][i] = yi[k];
            }
            if !tails_zero {
                self.y[k][y.len()..].fill(0.0);
            }
        }
    }

    pub fn positions(&self, y: &mut [V3]) {
        for (i, yi) in y.iter_mut().enumerate() {
            *yi = V3::new(self.y[0][i], self.y[1][i], self.y[2][i]);
        }
    }
}

impl Truth {
    pub fn fill(&mut self, header: Header, x: &RodState) {
        let same = same_grid(&self.header, &header, x.nodes());
        self.header = header;
        put(&mut self.p, &x.p, same);
        put(&mut self.r, &x.r, same);
        put(&mut self.v, &x.v, same);
        put(&mut self.w, &x.w, same);
    }

    pub fn state(&self, x: &mut RodState) {
        get(&mut x.p, &self.p);
        get(&mut x.r, &self.r);
        get(&mut x.v, &self.v);
        get(&mut x.w, &self.w);
    }

    /// Appends the encoding of the block `fill(header, x)` makes, without the block: the
    /// single-process run's loop encodes Truth for its recorder only, and filling a block
    /// first would copy each column into it and out again.
    pub fn encode_state(header: &Header, x: &RodState, out: &mut Vec<u8>) {
        let n = encode_header(header, out);
        out.reserve(8 * n * Truth::COLUMNS);
        for c in x.p.iter().chain(&x.r).chain(&x.v).chain(&x.w) {
            // a state on another grid than the header's: its entries up to n, zeros past them
            let used = c.len().min(n);
            encode_entries(&c[..used], out);
            out.resize(out.len() + 8 * (n - used), 0);
        }
    }
}

/// The (row, column) of each of [`Estimate::p_cov`]'s (and `r_cov`'s) six columns in the 3 × 3
/// covariance: xx, yy, zz, xy, xz, yz.
pub const COVARIANCE_ENTRIES: [(usize, usize); 6] =
    [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)];

impl Estimate {
    /// `q`, `u`: the estimate's edge strains, one per edge; `material`: the model's bending
    /// stiffness and density factors ([`Estimate::material`]), the same at every node. The
    /// covariance columns are zeroed: [`Estimate::set_covariance`] fills them.
    pub fn fill(&mut self, header: Header, x: &RodState, q: &[V3], u: &[V3], material: [f64; 2]) {
        let same = same_grid(&self.header, &header, x.nodes());
        self.header = header;
        put(&mut self.p, &x.p, same);
        put(&mut self.r, &x.r, same);
        put(&mut self.v, &x.v, same);
        put(&mut self.w, &x.w, same);
        for k in 0..3 {
            for j in 0..CAPACITY {
                self.q[k][j] = q.get(j).map_or(0.0, |v| v[k]);
                self.u[k][j] = u.get(j).map_or(0.0, |v| v[k]);
            }
        }
        let n = x.nodes();
        for (column, factor) in self.material.iter_mut().zip(material) {
            column[..n].fill(factor);
            if !same {
                column[n..].fill(0.0);
            }
        }
        for column in self.p_cov.iter_mut().chain(self.r_cov.iter_mut()) {
            match same {
                true => column[..n].fill(0.0),
                false => column.fill(0.0),
            }
        }
    }

    /// Node i's position and rotation-error covariance (m², rad²; [`Estimate::p_cov`]) from
    /// the full 3 × 3 matrices (their upper triangles are taken: symmetric).
    pub fn set_covariance(&mut self, i: usize, position: &M3, rotation: &M3) {
        for (k, &(a, b)) in COVARIANCE_ENTRIES.iter().enumerate() {
            self.p_cov[k][i] = position[(a, b)];
            self.r_cov[k][i] = rotation[(a, b)];
        }
    }

    /// Node i's position and rotation-error covariance as 3 × 3 matrices (m², rad²).
    pub fn covariance(&self, i: usize) -> (M3, M3) {
        let (mut p, mut r) = (M3::zeros(), M3::zeros());
        for (k, &(a, b)) in COVARIANCE_ENTRIES.iter().enumerate() {
            (p[(a, b)], p[(b, a)]) = (self.p_cov[k][i], self.p_cov[k][i]);
            (r[(a, b)], r[(b, a)]) = (self.r_cov[k][i], self.r_cov[k][i]);
        }
        (p, r)
    }

    /// The bending stiffness and density factors of the model behind the estimate (at the
    /// base node; the filter's are uniform).
    pub fn material(&self) -> [f64; 2] {
        [self.material[0][0], self.material[1][0]]
    }

    pub fn state(&self, x: &mut RodState) {
        get(&mut x.p, &self.p);
        get(&mut x.r, &self.r);
        get(&mut x.v, &self.v);
        get(&mut x.w, &self.w);
    }
}

impl Command {
    pub fn fill(&mut self, header: Header, u: &AppliedLoads) {
        let same = same_grid(&self.header, &header, u.force[0].len());
        self.header = header;
        put(&mut self.f, &u.force, same);
        put(&mut self.l, &u.moment, same);
        put(&mut self.f_rate, &u.force_rate, same);
        put(&mut self.l_rate, &u.moment_rate, same);
    }

    /// Keeps the loads and drops their rates: the command held as it is, not ramping on.
    pub fn zero_rates(&mut self) {
        self.f_rate.iter_mut().for_each(|c| c.fill(0.0));
        self.l_rate.iter_mut().for_each(|c| c.fill(0.0));
    }

    pub fn loads(&self, u: &mut AppliedLoads) {
        get(&mut u.force, &self.f);
        get(&mut u.moment, &self.l);
        get(&mut u.force_rate, &self.f_rate);
        get(&mut u.moment_rate, &self.l_rate);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::cosserat::Grid;
    use crate::so3;

    #[test]
    fn a_state_survives_the_round_trip_bit_for_bit() {
        let config = Config::default();
        let grid = Grid::new(config.rod.length, config.rod.nodes);
        let mut x = RodState::straight(&grid, &V3::zeros(), &so3::exp(&V3::new(0.1, -0.2, 0.3)));
        for i in 0..x.nodes() {
            let s = i as f64 * 0.37;
            x.set_velocity(i, &V3::new(s.sin(), s.cos(), 1.0 / (1.0 + s)));
            x.set_angular_velocity(i, &V3::new(-s, s * s, std::f64::consts::PI));
        }
        let mut t: Box<Truth> = boxed();
        t.fill(Header::new(7, 2e-4, x.nodes()), &x);
        let mut back = RodState::straight(&grid, &V3::zeros(), &so3::exp(&V3::zeros()));
        t.state(&mut back);
        assert_eq!(back, x);
        let grid = Layout::grid(x.nodes(), 0.5 / (x.nodes() as f64 - 1.0));
        assert!(grid.check(&t.header, "Truth", 7).is_ok());
    }

    #[test]
    fn a_block_refilled_on_a_smaller_grid_has_zero_tails() {
        // fills on 41, then 21 nodes (twice): past the grid every column is 0, as in a fresh
        // block — the tails are written when the grid changes, and kept when it does not
        let arc = |n: usize| {
            RodState::arc(
                &Grid::new(0.5, n),
                &V3::new(0.7, 0.0, 0.2),
                &V3::new(0.3, -0.1, 0.0),
            )
        };
        let mut t: Box<Truth> = boxed();
        t.fill(Header::new(1, 2e-4, 41), &arc(41));
        for k in 2..4 {
            t.fill(Header::new(k, 2e-4, 21), &arc(21));
            for col in t.columns() {
                assert!(col[21..].iter().all(|x| *x == 0.0), "tick {k}");
            }
        }
        let mut back =
            RodState::straight(&Grid::new(0.5, 21), &V3::zeros(), &so3::exp(&V3::zeros()));
        t.state(&mut back);
        assert_eq!(back, arc(21));
        // a frame of fewer markers, then the same markers again
        let s: Vec<f64> = (1..=8).map(|j| 0.05 * j as f64).collect();
        let y: Vec<V3> = s.iter().map(|&x| V3::new(x, -x, 2.0 * x)).collect();
        let mut m: Box<Measurement> = boxed();
        m.fill(Layout::markers(&s).header(1, 2e-4), &s, &y);
        for k in 2..4 {
            m.fill(Layout::markers(&s[..5]).header(k, 2e-4), &s[..5], &y[..5]);
            for col in m.columns() {
                assert!(col[5..].iter().all(|x| *x == 0.0), "frame {k}");
            }
            assert_eq!(m.y[2][4], 2.0 * s[4]);
        }
    }

    #[test]
    fn a_state_encodes_as_its_filled_block_does() {
        let x = RodState::arc(
            &Grid::new(0.5, 21),
            &V3::new(0.7, 0.0, 0.2),
            &V3::new(0.3, -0.1, 0.0),
        );
        for nodes in [21, 17, 25] {
            let header = Header::new(4, 2e-4, nodes);
            let mut t: Box<Truth> = boxed();
            t.fill(header, &x);
            let (mut filled, mut direct) = (vec![1u8], vec![1u8]);
            t.encode(&mut filled);
            Truth::encode_state(&header, &x, &mut direct);
            assert_eq!(direct, filled, "{nodes} nodes in the header");
        }
    }

    #[test]
    fn a_mismatched_block_is_named() {
        let (a, b) = (Layout::grid(21, 0.025), Layout::grid(41, 0.0125));
        let h = a.header(3, 2e-4);
        let e = b
            .check(&h, "Command", 3)
            .expect_err("41 ≠ 21 nodes")
            .to_string();
        assert!(
            e.contains("21 nodes 0.025 m apart")
                && e.contains("this run's is block version 3, 41 nodes"),
            "{e}"
        );
        let e = a
            .check(&h, "Command", 4)
            .expect_err("tick 3 ≠ 4")
            .to_string();
        assert!(e.contains("tick 3") && e.contains("protocol error"), "{e}");
        // the same count on another length, or markers elsewhere, is another grid
        assert_ne!(a.hash(), Layout::grid(21, 0.03).hash());
        assert_ne!(
            Layout::markers(&[0.1, 0.5]).hash(),
            Layout::markers(&[0.1, 0.4]).hash()
        );
        let e = Layout::markers(&[0.1, 0.4])
            .check(
                &Layout::markers(&[0.1, 0.5]).header(3, 2e-4),
                "Measurement",
                3,
            )
            .expect_err("other markers")
            .to_string();
        assert!(e.contains("2 markers"), "{e}");
    }

    #[test]
    fn an_encoded_block_decodes_to_itself() {
        let mut c: Box<Command> = boxed();
        c.header = Header::new(9, 2e-4, 7);
        for (k, col) in c.columns_mut().enumerate() {
            for (i, x) in col[..7].iter_mut().enumerate() {
                *x = (k as f64 + 0.1) * (i as f64 - 3.3).powi(3);
            }
        }
        let mut bytes = Vec::new();
        c.encode(&mut bytes);
        assert_eq!(bytes.len(), HEADER_BYTES + 8 * 7 * 12);
        let mut back: Box<Command> = boxed();
        back.f[0][100] = 5.0; // decoding clears what lies past the grid
        back.decode(&bytes).expect("decodes");
        let mut again = Vec::new();
        back.encode(&mut again);
        assert_eq!(again, bytes);
        assert_eq!(back.header, c.header);
        assert_eq!(back.f[0][100], 0.0);
        assert!(back.decode(&bytes[..bytes.len() - 1]).is_err());
        // a block last on a larger grid: its entries past the smaller one are cleared too
        let mut wide: Box<Command> = boxed();
        wide.header = Header::new(0, 2e-4, 12);
        wide.f[1][..12].fill(3.0);
        let mut wide_bytes = Vec::new();
        wide.encode(&mut wide_bytes);
        let mut reused: Box<Command> = boxed();
        reused.decode(&wide_bytes).expect("decodes");
        assert_eq!(reused.f[1][11], 3.0);
        reused.decode(&bytes).expect("decodes");
        assert_eq!(reused.f[1][7..12], [0.0; 5]);
        let mut again = Vec::new();
        reused.encode(&mut again);
        assert_eq!(again, bytes);
    }

    /// The digests hash each block's encoding: it holds every used entry and only those.
    #[test]
    fn the_digest_sees_every_used_entry_and_only_those() {
        let mut c: Box<Command> = boxed();
        c.header = Header::new(0, 2e-4, 5);
        let digest = |c: &Command| {
            let mut bytes = Vec::new();
            c.encode(&mut bytes);
            bytes
        };
        let d0 = digest(&c);
        c.l_rate[2][4] = 1e-300;
        let d1 = digest(&c);
        assert_ne!(d0, d1, "the last used entry of the last column counts");
        c.l_rate[2][5] = 1.0;
        assert_eq!(d1, digest(&c), "entries past the grid do not");
    }
}
