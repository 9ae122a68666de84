//! iceoryx2 transport: one publish-subscribe service plus one event service per edge.
//!
//! Service names are `<prefix><edge>` (default prefix `dynamo/cell0/`), the pub-sub and the
//! event service of an edge share the name (iceoryx2 keys services by name and pattern).
//! Every service is opened with the same quality of service (the payload type's [`EdgePayload::QOS`]), so the first
//! process to open an edge creates it and every later one (a restarted stage, an external
//! driver) opens it with compatible settings.
//!
//! Overflow: subscribers keep a small buffer with safe overflow (latest frame wins). A frame
//! that is overwritten in a buffer, or skipped because a newer one was already waiting, is a
//! drop; [`EdgeSubscriber`] counts every drop on its edge from sequence-number gaps, net of the
//! frames the producer reports as lost further upstream ([`FrameHeader::frames_lost_upstream`]),
//! so each lost frame is counted exactly once, on the edge where it was lost.

use crate::frames::*;
use crate::rt::now_ns;
use crate::PipelineError;
use dynamo_contract::camera::{CameraCapacity, CameraWord};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use std::cell::{Cell, RefCell};
use std::fmt::Debug;

/// The iceoryx2 service flavour: inter-process, owner-only permissions.
pub type Ipc = ipc::Service;

/// A pipeline edge: one pub-sub service plus its wake-up event service, named relative to
/// the service prefix. The stage graph ([`crate::graph`]) names the edges between stages;
/// the constants here are the built-in ones and the edges that cross the pipeline's boundary
/// (camera drivers, robot bridges, monitors).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Edge {
    /// Service name relative to the prefix.
    pub name: &'static str,
    /// External processes publish on it (camera drivers, robot bridges): its header fields
    /// are not trusted (`runtime::sanitize_driver_header`) and losses are counted on the
    /// driver's own `sequence`.
    pub from_drivers: bool,
}

impl Edge {
    /// An edge called `name`.
    pub const fn new(name: &'static str, from_drivers: bool) -> Self {
        Self { name, from_drivers }
    }
    /// capture (or a camera driver) -> crop: [`CameraFrame`].
    pub const CAMERA: Edge = Edge::new("camera", true);
    /// crop -> infer: [`CropTensor`].
    pub const TENSOR: Edge = Edge::new("tensor", false);
    /// infer -> cluster: [`AffordanceMaps`].
    pub const AFFORDANCE: Edge = Edge::new("affordance", false);
    /// cluster -> reach: [`GraspCandidates`].
    pub const CANDIDATES: Edge = Edge::new("candidates", false);
    /// reach -> consumers (robot controller, monitor): [`GraspDecision`].
    pub const DECISION: Edge = Edge::new("decision", false);
    /// robot bridge -> reach: [`RobotState`].
    pub const ROBOT_STATE: Edge = Edge::new("robot_state", true);
    /// every pipeline process -> monitors: [`crate::stats::StatsSample`], once a second.
    pub const STATS: Edge = Edge::new("stats", false);
}

/// Quality of service of an edge's pub-sub service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EdgeQos {
    /// Samples each subscriber can queue before the oldest is overwritten.
    pub subscriber_buffer: usize,
    /// Samples a subscriber may hold at once.
    pub subscriber_borrowed: usize,
    /// Subscriber ports on the service.
    pub max_subscribers: usize,
    /// Publisher ports on the service (2: a restarted stage may open before the old port is
    /// cleaned up).
    pub max_publishers: usize,
}

/// Frame edges: few slots, to bound shared memory (each subscriber slot reserves buffer +
/// borrowed samples in the publisher's segment).
pub const FRAME_QOS: EdgeQos = EdgeQos {
    subscriber_buffer: 2,
    subscriber_borrowed: 2,
    max_subscribers: 4,
    max_publishers: 2,
};

/// Small payloads read by several consumers (candidates, decisions).
pub const SMALL_QOS: EdgeQos = EdgeQos {
    subscriber_buffer: 4,
    subscriber_borrowed: 2,
    max_subscribers: 8,
    max_publishers: 2,
};

/// How a payload's memory travels in iceoryx2: as the fixed-size type itself, or as a slice
/// whose length the publisher fixes at start-up (the camera frame's words).
///
/// iceoryx2 implements its port and sample methods separately for sized payloads and for
/// slices; this trait names the few the pipeline uses so that its generic code serves both.
pub trait Wire: IceoryxSend + Debug + 'static {
    /// Open or create the service the builder describes.
    fn open_or_create(builder: PubSubBuilder<Self>) -> Result<PubSubFactory<Self>, String>;

    /// The next waiting sample, if any.
    fn receive(
        subscriber: &Subscriber<Ipc, Self, FrameHeader>,
    ) -> Result<Option<Sample<Ipc, Self, FrameHeader>>, String>;

    /// A received sample's payload memory.
    fn payload(sample: &Sample<Ipc, Self, FrameHeader>) -> &Self;

    /// A loaned sample's payload memory.
    fn payload_mut(sample: &mut SampleMut<Ipc, Self, FrameHeader>) -> &mut Self;

    /// Create a publisher port; `slice_len` is the slot size in elements for a slice.
    fn create_publisher(
        factory: &PubSubFactory<Self>,
        max_loans: usize,
        slice_len: usize,
    ) -> Result<Publisher<Ipc, Self, FrameHeader>, String>;

    /// Loan a sample of `slice_len` elements (fixed-size types: the one value). The memory is
    /// not zeroed: see [`EdgePublisher::loan`].
    fn loan(
        publisher: &Publisher<Ipc, Self, FrameHeader>,
        slice_len: usize,
    ) -> Result<SampleMut<Ipc, Self, FrameHeader>, String>;
}

/// A publish-subscribe service builder carrying `W`.
pub type PubSubBuilder<W> =
    iceoryx2::service::builder::publish_subscribe::Builder<W, FrameHeader, Ipc>;

/// A publish-subscribe service factory carrying `W`.
pub type PubSubFactory<W> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, W, FrameHeader>;

impl<T: ZeroCopySend + Debug + 'static> Wire for T {
    fn open_or_create(builder: PubSubBuilder<Self>) -> Result<PubSubFactory<Self>, String> {
        builder.open_or_create().map_err(|e| format!("{e:?}"))
    }

    fn receive(
        subscriber: &Subscriber<Ipc, Self, FrameHeader>,
    ) -> Result<Option<Sample<Ipc, Self, FrameHeader>>, String> {
        subscriber.receive().map_err(|e| format!("{e:?}"))
    }

    fn payload(sample: &Sample<Ipc, Self, FrameHeader>) -> &Self {
        sample.payload()
    }

    fn payload_mut(sample: &mut SampleMut<Ipc, Self, FrameHeader>) -> &mut Self {
        sample.payload_mut()
    }

    fn create_publisher(
        factory: &PubSubFactory<Self>,
        max_loans: usize,
        _slice_len: usize,
    ) -> Result<Publisher<Ipc, Self, FrameHeader>, String> {
        factory
            .publisher_builder()
            .max_loaned_samples(max_loans)
            .create()
            .map_err(|e| format!("{e:?}"))
    }

    fn loan(
        publisher: &Publisher<Ipc, Self, FrameHeader>,
        _slice_len: usize,
    ) -> Result<SampleMut<Ipc, Self, FrameHeader>, String> {
        let sample = publisher.loan_uninit().map_err(|e| format!("{e:?}"))?;
        // SAFETY: see EdgePublisher::loan: all-POD payload in kernel-initialised memory.
        Ok(unsafe { sample.assume_init() })
    }
}

impl Wire for [CameraWord] {
    fn open_or_create(builder: PubSubBuilder<Self>) -> Result<PubSubFactory<Self>, String> {
        builder.open_or_create().map_err(|e| format!("{e:?}"))
    }

    fn receive(
        subscriber: &Subscriber<Ipc, Self, FrameHeader>,
    ) -> Result<Option<Sample<Ipc, Self, FrameHeader>>, String> {
        subscriber.receive().map_err(|e| format!("{e:?}"))
    }

    fn payload(sample: &Sample<Ipc, Self, FrameHeader>) -> &Self {
        sample.payload()
    }

    fn payload_mut(sample: &mut SampleMut<Ipc, Self, FrameHeader>) -> &mut Self {
        sample.payload_mut()
    }

    fn create_publisher(
        factory: &PubSubFactory<Self>,
        max_loans: usize,
        slice_len: usize,
    ) -> Result<Publisher<Ipc, Self, FrameHeader>, String> {
        // Static: a loan above the slot size fails instead of reallocating the segment.
        factory
            .publisher_builder()
            .max_loaned_samples(max_loans)
            .initial_max_slice_len(slice_len)
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(|e| format!("{e:?}"))
    }

    fn loan(
        publisher: &Publisher<Ipc, Self, FrameHeader>,
        slice_len: usize,
    ) -> Result<SampleMut<Ipc, Self, FrameHeader>, String> {
        let sample = publisher
            .loan_slice_uninit(slice_len)
            .map_err(|e| format!("{e:?}"))?;
        // SAFETY: as for fixed-size payloads: u64 words, any bit pattern valid.
        Ok(unsafe { sample.assume_init() })
    }
}

/// A payload type that travels on an edge.
pub trait EdgePayload: Debug + 'static {
    /// What iceoryx2 carries: `Self` for fixed-size payloads, `[CameraWord]` for the camera.
    type Wire: Wire + ?Sized;
    /// The edge it travels on in the built-in graph (tools and drivers open it by type).
    const EDGE: Edge;
    /// The QoS of every edge that carries it.
    const QOS: EdgeQos;
    /// Validation of a sample written by another process (sizes, counts, finite numbers).
    fn validate(&self) -> Result<(), RejectReason>;
    /// The payload over a received sample's memory.
    fn view(wire: &Self::Wire) -> &Self;
    /// The payload over a loaned sample's memory.
    fn view_mut(wire: &mut Self::Wire) -> &mut Self;
    /// Elements per loaned sample ([`Wire::loan`]); 1 for fixed-size payloads.
    fn slice_len(camera: &CameraCapacity) -> usize {
        let _ = camera;
        1
    }
    /// Bytes of one sample's payload.
    fn sample_bytes(camera: &CameraCapacity) -> usize;
}

/// A fixed-size payload is its own wire type.
macro_rules! fixed_size_views {
    () => {
        type Wire = Self;
        fn sample_bytes(_camera: &CameraCapacity) -> usize {
            core::mem::size_of::<Self>()
        }
        fn view(wire: &Self) -> &Self {
            wire
        }
        fn view_mut(wire: &mut Self) -> &mut Self {
            wire
        }
    };
}

impl EdgePayload for CameraFrame {
    type Wire = [CameraWord];
    const EDGE: Edge = Edge::CAMERA;
    const QOS: EdgeQos = FRAME_QOS;
    fn validate(&self) -> Result<(), RejectReason> {
        CameraFrame::validate(self)
    }
    fn view(wire: &[CameraWord]) -> &Self {
        CameraFrame::from_words(wire)
    }
    fn view_mut(wire: &mut [CameraWord]) -> &mut Self {
        CameraFrame::from_words_mut(wire)
    }
    fn slice_len(camera: &CameraCapacity) -> usize {
        camera.words()
    }
    fn sample_bytes(camera: &CameraCapacity) -> usize {
        camera.bytes()
    }
}
impl EdgePayload for CropTensor {
    fixed_size_views!();
    const EDGE: Edge = Edge::TENSOR;
    const QOS: EdgeQos = FRAME_QOS;
    fn validate(&self) -> Result<(), RejectReason> {
        CropTensor::validate(self)
    }
}
impl EdgePayload for AffordanceMaps {
    fixed_size_views!();
    const EDGE: Edge = Edge::AFFORDANCE;
    // 1.9 MiB samples (the maps carry their tensor): few slots.
    const QOS: EdgeQos = FRAME_QOS;
    fn validate(&self) -> Result<(), RejectReason> {
        AffordanceMaps::validate(self)
    }
}
impl EdgePayload for GraspCandidates {
    fixed_size_views!();
    const EDGE: Edge = Edge::CANDIDATES;
    const QOS: EdgeQos = SMALL_QOS;
    fn validate(&self) -> Result<(), RejectReason> {
        GraspCandidates::validate(self)
    }
}
impl EdgePayload for GraspDecision {
    fixed_size_views!();
    const EDGE: Edge = Edge::DECISION;
    const QOS: EdgeQos = SMALL_QOS;
    fn validate(&self) -> Result<(), RejectReason> {
        if DecisionStatus::from_code(self.status).is_none() {
            return Err(RejectReason::CorruptSample);
        }
        Ok(())
    }
}
impl EdgePayload for crate::stats::StatsSample {
    fixed_size_views!();
    const EDGE: Edge = Edge::STATS;
    // One publisher per pipeline process (up to one per stage in process mode).
    const QOS: EdgeQos = EdgeQos {
        subscriber_buffer: 8,
        subscriber_borrowed: 2,
        max_subscribers: 8,
        max_publishers: 8,
    };
    fn validate(&self) -> Result<(), RejectReason> {
        Ok(())
    }
}
impl EdgePayload for RobotState {
    fixed_size_views!();
    const EDGE: Edge = Edge::ROBOT_STATE;
    const QOS: EdgeQos = EdgeQos {
        subscriber_buffer: 2,
        subscriber_borrowed: 2,
        max_subscribers: 8,
        max_publishers: 2,
    };
    fn validate(&self) -> Result<(), RejectReason> {
        if self.is_valid() {
            Ok(())
        } else {
            Err(RejectReason::CorruptSample)
        }
    }
}

/// The longest edge name (with `robot_state`, the longest service name a pipeline builds).
const LONGEST_EDGE: &str = "robot_state";
/// The longest node name a pipeline builds: `dynamo_<stage>_<pid>` or `dynamo_monitor_<pid>`.
const LONGEST_NODE: &str = "dynamo_monitor_4294967295";

/// Check that the names a configuration makes fit iceoryx2's limits, so `dynamo config
/// check` refuses what start-up would (a 300-character prefix would pass validation and fail
/// with iceoryx2's `ExceedsMaximumLength` when the first service opens).
pub fn check_names(cfg: &dynamo_rt_config::Config) -> Result<(), dynamo_rt_config::ConfigError> {
    let prefix = cfg.pipeline.service_prefix();
    let longest = format!("{prefix}{LONGEST_EDGE}");
    if longest.len() > ServiceName::max_len() || ServiceName::new(&longest).is_err() {
        return Err(dynamo_rt_config::ConfigError::Invalid {
            key: "pipeline.prefix".into(),
            value: format!("{prefix:?}"),
            why: format!(
                "service names would be up to {} characters ({longest:?}); iceoryx2 allows {}",
                longest.len(),
                ServiceName::max_len()
            ),
        });
    }
    if NodeName::new(LONGEST_NODE).is_err() {
        return Err(dynamo_rt_config::ConfigError::Invalid {
            key: "pipeline".into(),
            value: LONGEST_NODE.into(),
            why: format!(
                "node names are limited to {} characters",
                NodeName::max_len()
            ),
        });
    }
    let fp = &cfg.pipeline.iceoryx2_file_prefix;
    if FileName::new(fp.as_bytes()).is_err() {
        return Err(dynamo_rt_config::ConfigError::Invalid {
            key: "pipeline.iceoryx2_file_prefix".into(),
            value: format!("{fp:?}"),
            why: "not a valid iceoryx2 file name prefix".into(),
        });
    }
    Ok(())
}

/// Where the services live: the service-name prefix and the iceoryx2 configuration.
#[derive(Debug, Clone)]
pub struct Transport {
    prefix: String,
    iox: iceoryx2::config::Config,
    camera: CameraCapacity,
    populate: bool,
}

/// The camera edge's capacity a configuration asks for (`camera.max_width`, `max_height`,
/// `colour`).
pub fn camera_capacity(cfg: &dynamo_rt_config::Config) -> CameraCapacity {
    CameraCapacity {
        max_width: cfg.camera.max_width as u32,
        max_height: cfg.camera.max_height as u32,
        colour: cfg.camera.colour,
    }
}

/// Remove the global management segments (`/dev/shm/<file prefix>..global_mgmt`, 16 bytes,
/// which iceoryx2 keeps for every file prefix by design) of every file prefix that starts with
/// `prefix_start`. For a tool that used a file prefix of its own (a bench, a test) once its
/// nodes are gone; with a prefix per run they would otherwise pile up in /dev/shm.
pub fn remove_global_segments(prefix_start: &str) {
    let Ok(dir) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    for e in dir.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with(prefix_start) && name.ends_with(".global_mgmt") {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

fn transport_err(what: impl Into<String>, e: impl Debug) -> PipelineError {
    PipelineError::Transport {
        what: what.into(),
        detail: format!("{e:?}"),
    }
}

impl Transport {
    /// A transport with a service prefix (`dynamo/cell0/`) and an iceoryx2 file prefix for
    /// /dev/shm and /tmp/iceoryx2 entries (iceoryx2's default is `iox2_`; tests use a unique
    /// one per run so parallel runs never share services and cleanup can be checked).
    pub fn new(service_prefix: &str, file_prefix: &str) -> Result<Self, PipelineError> {
        let mut iox = iceoryx2::config::Config::default();
        iox.global.prefix = FileName::new(file_prefix.as_bytes())
            .map_err(|e| transport_err(format!("iceoryx2 file prefix {file_prefix:?}"), e))?;
        Ok(Self {
            prefix: service_prefix.to_string(),
            iox,
            camera: camera_capacity(&dynamo_rt_config::Config::default()),
            populate: dynamo_rt_config::Config::default()
                .pipeline
                .populate_shared_memory,
        })
    }

    /// From the pipeline configuration.
    pub fn from_config(cfg: &dynamo_rt_config::Config) -> Result<Self, PipelineError> {
        Ok(Self::new(
            &cfg.pipeline.service_prefix(),
            &cfg.pipeline.iceoryx2_file_prefix,
        )?
        .with_camera_capacity(camera_capacity(cfg))
        .with_populated_segments(cfg.pipeline.populate_shared_memory))
    }

    /// Whether ports map every page of their shared-memory segments up front (on by default;
    /// `pipeline.populate_shared_memory`, [`EdgeSubscriber::populate_new_segments`]).
    pub fn with_populated_segments(mut self, populate: bool) -> Self {
        self.populate = populate;
        self
    }

    /// The size of the camera samples this transport's publishers loan (the default
    /// configuration's otherwise).
    pub fn with_camera_capacity(mut self, camera: CameraCapacity) -> Self {
        self.camera = camera;
        self
    }

    /// The camera edge's capacity.
    pub fn camera_capacity(&self) -> CameraCapacity {
        self.camera
    }

    /// Service-name prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The iceoryx2 configuration (file prefix, directories).
    pub fn iceoryx2_config(&self) -> &iceoryx2::config::Config {
        &self.iox
    }

    /// Full service name of an edge.
    pub fn service_name(&self, edge: Edge) -> String {
        format!("{}{}", self.prefix, edge.name)
    }

    /// Create a node (one per stage thread or process). Signal handling is disabled: the
    /// pipeline installs its own SIGINT/SIGTERM handling so shutdown stays in its hands.
    pub fn node(&self, name: &str) -> Result<Node<Ipc>, PipelineError> {
        let node_name =
            NodeName::new(name).map_err(|e| transport_err(format!("node name {name:?}"), e))?;
        NodeBuilder::new()
            .name(&node_name)
            .config(&self.iox)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| transport_err(format!("creating node {name:?}"), e))
    }

    fn pubsub<T: EdgePayload + ?Sized>(
        &self,
        node: &Node<Ipc>,
        edge: Edge,
    ) -> Result<PubSubFactory<T::Wire>, PipelineError> {
        let name = self.service_name(edge);
        let service_name: ServiceName = name
            .as_str()
            .try_into()
            .map_err(|e| transport_err(format!("service name {name:?}"), e))?;
        let q = T::QOS;
        let builder = node
            .service_builder(&service_name)
            .publish_subscribe::<T::Wire>()
            .user_header::<FrameHeader>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(q.subscriber_buffer)
            .subscriber_max_borrowed_samples(q.subscriber_borrowed)
            .max_subscribers(q.max_subscribers)
            .max_publishers(q.max_publishers)
            .history_size(0);
        T::Wire::open_or_create(builder).map_err(|e| PipelineError::Transport {
            what: format!("opening publish-subscribe service {name:?}"),
            detail: e,
        })
    }

    fn event(
        &self,
        node: &Node<Ipc>,
        edge: Edge,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, PipelineError> {
        let name = self.service_name(edge);
        let service_name: ServiceName = name
            .as_str()
            .try_into()
            .map_err(|e| transport_err(format!("service name {name:?}"), e))?;
        node.service_builder(&service_name)
            .event()
            .max_notifiers(8)
            .max_listeners(8)
            .open_or_create()
            .map_err(|e| transport_err(format!("opening event service {name:?}"), e))
    }

    /// Publisher (and wake-up notifier) on the payload type's built-in edge.
    pub fn publisher<T: EdgePayload + ?Sized>(
        &self,
        node: &Node<Ipc>,
    ) -> Result<EdgePublisher<T>, PipelineError> {
        self.publisher_on(node, T::EDGE)
    }

    /// Publisher (and wake-up notifier) on `edge`.
    pub fn publisher_on<T: EdgePayload + ?Sized>(
        &self,
        node: &Node<Ipc>,
        edge: Edge,
    ) -> Result<EdgePublisher<T>, PipelineError> {
        let slice_len = T::slice_len(&self.camera);
        let publisher = T::Wire::create_publisher(&self.pubsub::<T>(node, edge)?, 2, slice_len)
            .map_err(|e| PipelineError::Transport {
                what: format!("publisher on {:?}", self.service_name(edge)),
                detail: e,
            })?;
        if self.populate {
            populate_publisher_segment::<T>(&publisher, slice_len);
        }
        let notifier = self
            .event(node, edge)?
            .notifier_builder()
            .create()
            .map_err(|e| transport_err(format!("notifier on {:?}", self.service_name(edge)), e))?;
        Ok(EdgePublisher {
            publisher,
            notifier,
            published: 0,
            slice_len,
        })
    }

    /// Subscribers on an edge now: a driver can wait for the pipeline to listen before it
    /// creates its publisher, so that none of its frames goes to nobody.
    pub fn subscriber_count<T: EdgePayload + ?Sized>(
        &self,
        node: &Node<Ipc>,
    ) -> Result<usize, PipelineError> {
        Ok(self
            .pubsub::<T>(node, T::EDGE)?
            .dynamic_config()
            .number_of_subscribers())
    }

    /// Subscriber (and wake-up listener) on the payload type's built-in edge.
    pub fn subscriber<T: EdgePayload + ?Sized>(
        &self,
        node: &Node<Ipc>,
    ) -> Result<EdgeSubscriber<T>, PipelineError> {
        self.subscriber_on(node, T::EDGE)
    }

    /// Subscriber (and wake-up listener) on `edge`.
    pub fn subscriber_on<T: EdgePayload + ?Sized>(
        &self,
        node: &Node<Ipc>,
        edge: Edge,
    ) -> Result<EdgeSubscriber<T>, PipelineError> {
        let factory = self.pubsub::<T>(node, edge)?;
        // The publishers that exist now: their numbering began before we could see it.
        let mut preexisting = [0u128; TRACKED_PUBLISHERS];
        let mut n = 0;
        factory.dynamic_config().list_publishers(|p| {
            if n < TRACKED_PUBLISHERS {
                preexisting[n] = p.publisher_id.value();
                n += 1;
            }
            CallbackProgression::Continue
        });
        let subscriber = factory.subscriber_builder().create().map_err(|e| {
            transport_err(format!("subscriber on {:?}", self.service_name(edge)), e)
        })?;
        let listener = self
            .event(node, edge)?
            .listener_builder()
            .create()
            .map_err(|e| transport_err(format!("listener on {:?}", self.service_name(edge)), e))?;
        Ok(EdgeSubscriber {
            subscriber,
            listener,
            tracker: RefCell::new(PublisherTrackers::new(&preexisting[..n])),
            unpopulated: Cell::new(Unpopulated::Nothing),
            populate: self.populate,
            received: Cell::new(0),
            from_drivers: edge.from_drivers,
        })
    }
}

/// Map every page of a new publisher's data segment before the first frame
/// ([`crate::rt::populate_mapping_containing`]): the pool hands its slots out in no fixed
/// order, and one first written after the warm-up would fault all its pages on the hot path.
/// Best effort: where the kernel cannot (before Linux 5.14), the faults stay where they were,
/// visible in the run table's `faults/f`.
fn populate_publisher_segment<T: EdgePayload + ?Sized>(
    publisher: &Publisher<Ipc, T::Wire, FrameHeader>,
    slice_len: usize,
) {
    if let Ok(mut probe) = T::Wire::loan(publisher, slice_len) {
        let addr = (T::Wire::payload_mut(&mut probe) as *mut T::Wire).cast::<u8>() as usize;
        drop(probe); // unsent: back to the pool
        let _ = crate::rt::populate_mapping_containing(addr, crate::rt::Access::Write);
    }
}

/// The most of a publisher's segment a subscriber populates between two frames
/// ([`EdgeSubscriber::populate_new_segments`]): 8 MiB, ~1-2 ms here; the camera's 55 MB
/// segment takes seven frames.
pub const POPULATE_STEP_BYTES: usize = 8 << 20;

/// A subscriber's progress populating a new publisher's segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Unpopulated {
    /// Nothing left.
    Nothing,
    /// An address in the segment, whose mapping is still to be looked up.
    Pending(usize),
    /// `[start, end)` of the mapping still to populate.
    Range(usize, usize),
}

/// Sending side of an edge.
pub struct EdgePublisher<T: EdgePayload + ?Sized> {
    publisher: Publisher<Ipc, T::Wire, FrameHeader>,
    notifier: Notifier<Ipc>,
    published: u64,
    slice_len: usize,
}

/// A loaned output sample, written in place in shared memory (`T::view_mut(s.payload_mut())`
/// is the payload).
pub type OutSample<T> = SampleMut<Ipc, <T as EdgePayload>::Wire, FrameHeader>;
/// A received input sample, read in place from shared memory (`T::view(s.payload())`).
pub type InSample<T> = Sample<Ipc, <T as EdgePayload>::Wire, FrameHeader>;

impl<T: EdgePayload + ?Sized> EdgePublisher<T> {
    /// Loan a sample from the shared-memory segment to write the payload in place.
    ///
    /// The payload is not zeroed (a 2.25 MiB memset per frame would cost more than the copy the
    /// transport avoids). Every payload type is plain integers and floats, for which any bit
    /// pattern is a valid value, and the segment's memory was zero-filled by the kernel when it
    /// was mapped and is only ever written with such values: producers overwrite the fields and
    /// the pixel prefix they publish, consumers read only what the sizes in the payload cover.
    pub fn loan(&self) -> Result<OutSample<T>, PipelineError> {
        T::Wire::loan(&self.publisher, self.slice_len).map_err(|e| PipelineError::Transport {
            what: "loaning a sample".into(),
            detail: e,
        })
    }

    /// The payload of a sample this publisher loaned, to write it in place.
    pub fn payload_mut<'s>(&self, sample: &'s mut OutSample<T>) -> &'s mut T {
        T::view_mut(T::Wire::payload_mut(sample))
    }

    /// Stamp the header's publish time, send, and wake the subscribers; returns the publish
    /// time (CLOCK_MONOTONIC ns).
    pub fn send(
        &mut self,
        mut sample: OutSample<T>,
        mut header: FrameHeader,
    ) -> Result<u64, PipelineError> {
        let publish_time_ns = now_ns();
        header.publish_time_ns = publish_time_ns;
        header.edge_sequence = self.published as u32;
        *sample.user_header_mut() = header;
        sample
            .send()
            .map_err(|e| transport_err("sending a sample", e))?;
        self.published += 1;
        // A notify failure only delays wake-up until the subscriber's next timeout.
        let _ = self.notifier.notify();
        Ok(publish_time_ns)
    }

    /// Samples sent so far.
    pub fn published(&self) -> u64 {
        self.published
    }

    /// Connect to subscribers that appeared since the last send.
    pub fn update_connections(&self) {
        let _ = self.publisher.update_connections();
    }
}

/// The largest sequence gap counted as lost frames; a larger jump (or a step back) is the
/// producer restarting its numbering (a restarted driver, a second publisher), counted as a
/// restart instead of as billions of drops.
pub const MAX_SEQUENCE_GAP: u64 = 1000;

/// Counts frames lost on one edge from one publisher's sequence gaps, net of upstream losses.
#[derive(Debug, Default, Clone, Copy)]
pub struct DropTracker {
    last: Option<(u64, u64)>,
    /// The publisher appeared after this edge's subscriber: its frames before the first one
    /// taken were sent to us and lost (see [`DropTracker::observe`]).
    pub counts_from_zero: bool,
    /// Frames lost on this edge so far.
    pub drops: u64,
    /// Times the producer's numbering restarted (stepped back, repeated, or jumped by more
    /// than [`MAX_SEQUENCE_GAP`]).
    pub restarts: u64,
}

impl DropTracker {
    /// Account for one received header (in arrival order).
    pub fn observe(&mut self, header: &FrameHeader) {
        let seq = header.sequence;
        let lost_up = header.frames_lost_upstream;
        match self.last {
            Some((last_seq, last_lost_up)) => {
                let upstream_new = lost_up.saturating_sub(last_lost_up);
                match seq.checked_sub(last_seq) {
                    Some(step) if step >= 1 && step - 1 <= MAX_SEQUENCE_GAP + upstream_new => {
                        self.drops += (step - 1).saturating_sub(upstream_new);
                    }
                    // Back, repeated or far ahead: a new numbering; resynchronise.
                    _ => self.restarts += 1,
                }
            }
            // The first frame of a publisher that appeared after us: producers number from
            // 0, so frames 0..seq were sent and lost before this edge took one (overwritten
            // in its buffer). A first number beyond MAX_SEQUENCE_GAP is not a fresh numbering.
            None if self.counts_from_zero && seq <= MAX_SEQUENCE_GAP + lost_up => {
                self.drops += seq.saturating_sub(lost_up);
            }
            None => {}
        }
        self.last = Some((seq, lost_up));
    }

    /// Forget the last sequence (the next header starts a new run).
    pub fn reset(&mut self) {
        self.last = None;
    }
}

/// Publishers tracked at once per edge (the largest `max_publishers` of any [`EdgePayload::QOS`]).
const TRACKED_PUBLISHERS: usize = 8;

/// One [`DropTracker`] per publisher of an edge, so that two publishers' interleaved
/// numberings (a driver and its restarted successor, or a second driver) are each checked
/// for gaps on their own and every gap is attributed to the publisher that made it. Fixed
/// slots (no allocation); the least recently seen publisher's slot is reused, its counts kept.
#[derive(Debug, Default, Clone, Copy)]
pub struct PublisherTrackers {
    slots: [Option<(u128, DropTracker, u64)>; TRACKED_PUBLISHERS],
    /// Publishers that existed when the subscriber was created.
    preexisting: [Option<u128>; TRACKED_PUBLISHERS],
    retired_drops: u64,
    retired_restarts: u64,
    /// Frames counted as lost by the edge itself (stale samples, unmatched joins).
    extra_drops: u64,
    seen: u64,
    publishers_seen: u64,
    /// Downstream edges: the camera sequence and upstream loss count of the last sample.
    last_camera: Option<(u64, u64)>,
}

impl PublisherTrackers {
    /// Trackers for an edge whose subscriber saw `preexisting` publishers at its creation.
    /// Each publisher numbers its own samples from 0 (a camera its frames, a stage its
    /// `edge_sequence`).
    pub fn new(preexisting: &[u128]) -> Self {
        let mut t = Self::default();
        for (slot, id) in t.preexisting.iter_mut().zip(preexisting) {
            *slot = Some(*id);
        }
        t
    }

    /// Account for one sample from `publisher`, numbered `header.sequence` by it. On
    /// downstream edges `camera` carries the sample's camera sequence and upstream loss
    /// count: when a new publisher takes over (a restarted stage), the frames between the
    /// last one of its predecessor and its first were lost in the restart, net of what
    /// upstream counted (as one tracker over the camera numbers would count them). Returns
    /// whether `publisher` took a slot with this sample (its first one, or its first since
    /// more than [`TRACKED_PUBLISHERS`] others pushed it out).
    pub fn observe(
        &mut self,
        publisher: u128,
        header: &FrameHeader,
        camera: Option<(u64, u64)>,
    ) -> bool {
        self.seen += 1;
        let now = self.seen;
        let mut new_publisher = false;
        let idx = match self
            .slots
            .iter()
            .position(|s| s.is_some_and(|(id, _, _)| id == publisher))
        {
            Some(i) => i,
            None => {
                // A publisher we have not seen: after the first, a new producer (a restarted
                // or a second driver) is a restart of the edge's numbering.
                if self.publishers_seen > 0 {
                    self.retired_restarts += 1;
                    if let (Some((seq, lost)), Some((last_seq, last_lost))) =
                        (camera, self.last_camera)
                    {
                        if !self.preexisting.contains(&Some(publisher)) {
                            let upstream_new = lost.saturating_sub(last_lost);
                            if let Some(step) = seq.checked_sub(last_seq) {
                                if step >= 1 && step - 1 <= MAX_SEQUENCE_GAP + upstream_new {
                                    // The new publisher's own frames before this one are
                                    // counted by its tracker (first-frame rule), not here.
                                    let own_before = if header.sequence <= MAX_SEQUENCE_GAP {
                                        header.sequence
                                    } else {
                                        0
                                    };
                                    self.retired_drops += (step - 1)
                                        .saturating_sub(upstream_new)
                                        .saturating_sub(own_before);
                                }
                            }
                        }
                    }
                }
                self.publishers_seen += 1;
                // An empty slot, else the least recently seen publisher's.
                let (i, _) = self
                    .slots
                    .iter()
                    .enumerate()
                    .min_by_key(|(_, s)| s.map_or(0, |(_, _, used)| used))
                    .expect("TRACKED_PUBLISHERS > 0");
                if let Some((_, old, _)) = self.slots[i] {
                    self.retired_drops += old.drops;
                    self.retired_restarts += old.restarts;
                }
                let tracker = DropTracker {
                    counts_from_zero: !self.preexisting.contains(&Some(publisher)),
                    ..Default::default()
                };
                self.slots[i] = Some((publisher, tracker, now));
                new_publisher = true;
                i
            }
        };
        if let Some((_, tracker, used)) = &mut self.slots[idx] {
            tracker.observe(header);
            *used = now;
        }
        if camera.is_some() {
            self.last_camera = camera;
        }
        new_publisher
    }

    /// Count `n` frames as lost on this edge.
    pub fn add_drops(&mut self, n: u64) {
        self.extra_drops += n;
    }

    /// Frames lost on this edge so far, over all publishers.
    pub fn drops(&self) -> u64 {
        self.retired_drops
            + self.extra_drops
            + self
                .slots
                .iter()
                .flatten()
                .map(|(_, t, _)| t.drops)
                .sum::<u64>()
    }

    /// Restarts of the edge's numbering so far, over all publishers (see
    /// [`DropTracker::restarts`]), plus every new publisher after the first.
    pub fn restarts(&self) -> u64 {
        self.retired_restarts
            + self
                .slots
                .iter()
                .flatten()
                .map(|(_, t, _)| t.restarts)
                .sum::<u64>()
    }
}

/// Receiving side of an edge.
pub struct EdgeSubscriber<T: EdgePayload + ?Sized> {
    subscriber: Subscriber<Ipc, T::Wire, FrameHeader>,
    listener: Listener<Ipc>,
    tracker: RefCell<PublisherTrackers>,
    /// What is left to populate of the segment of a publisher first received from:
    /// `Pending(addr)` until its mapping is looked up, then the range left.
    unpopulated: Cell<Unpopulated>,
    populate: bool,
    received: Cell<u64>,
    from_drivers: bool,
}

impl<T: EdgePayload + ?Sized> EdgeSubscriber<T> {
    fn observe(&self, sample: &InSample<T>) {
        let publisher = sample.header().publisher_id().value();
        let mut header = *sample.user_header();
        // Gaps are counted per publisher on what it numbers itself: a driver its camera
        // sequence (its loss counter is not ours to trust), the pipeline's publishers their
        // edge_sequence (so two cameras' interleaved numbers cannot hide a loss downstream).
        let camera = (!self.from_drivers).then_some((header.sequence, header.frames_lost_upstream));
        if !self.from_drivers {
            header.sequence = u64::from(header.edge_sequence);
        }
        header.frames_lost_upstream = 0;
        let new_publisher = self
            .tracker
            .borrow_mut()
            .observe(publisher, &header, camera);
        if self.populate && new_publisher {
            // The first sample of a publisher: its segment was just mapped here. Remember
            // where, for [`EdgeSubscriber::populate_new_segments`] after the frame.
            let addr = (T::Wire::payload(sample) as *const T::Wire).cast::<u8>() as usize;
            self.unpopulated.set(Unpopulated::Pending(addr));
        }
        self.received.set(self.received.get() + 1);
    }

    /// The newest waiting sample, if any. Older waiting samples are released and counted as
    /// drops (latest frame wins); gaps in the sequence are counted too.
    pub fn latest(&self) -> Result<Option<InSample<T>>, PipelineError> {
        let mut newest: Option<InSample<T>> = None;
        loop {
            match T::Wire::receive(&self.subscriber) {
                Ok(Some(s)) => {
                    self.observe(&s);
                    if newest.is_some() {
                        // The one we held is stale now: a drop on this edge.
                        self.add_drops(1);
                    }
                    newest = Some(s);
                }
                Ok(None) => return Ok(newest),
                Err(e) => {
                    return Err(PipelineError::Transport {
                        what: "receiving a sample".into(),
                        detail: e,
                    })
                }
            }
        }
    }

    /// Map the pages of the segment of a publisher this subscriber took its first sample
    /// from ([`crate::rt::populate_range`]), so that no slot of it faults when first read
    /// later; a no-op once done. A stage calls it after each frame is sent, and each call maps
    /// at most [`POPULATE_STEP_BYTES`]: a whole camera segment (55 MB here) at once took the
    /// stage 8-16 ms, and under load long enough for the next frame to wait behind a newer one
    /// and be dropped. Best effort, as for publishers.
    pub fn populate_new_segments(&self) {
        let (start, end) = match self.unpopulated.get() {
            Unpopulated::Nothing => return,
            Unpopulated::Pending(addr) => match crate::rt::mapping_containing(addr) {
                Ok(range) => range,
                Err(_) => return self.unpopulated.set(Unpopulated::Nothing),
            },
            Unpopulated::Range(start, end) => (start, end),
        };
        let step_end = end.min(start + POPULATE_STEP_BYTES);
        let done = crate::rt::populate_range(start, step_end, crate::rt::Access::Read).is_err()
            || step_end == end;
        self.unpopulated.set(if done {
            Unpopulated::Nothing
        } else {
            Unpopulated::Range(step_end, end)
        });
    }

    /// The oldest waiting sample (in-order consumption, for recorders and joins).
    pub fn next(&self) -> Result<Option<InSample<T>>, PipelineError> {
        match T::Wire::receive(&self.subscriber) {
            Ok(Some(s)) => {
                self.observe(&s);
                Ok(Some(s))
            }
            Ok(None) => Ok(None),
            Err(e) => Err(PipelineError::Transport {
                what: "receiving a sample".into(),
                detail: e,
            }),
        }
    }

    /// The payload of a sample this subscriber received.
    pub fn payload<'s>(&self, sample: &'s InSample<T>) -> &'s T {
        T::view(T::Wire::payload(sample))
    }

    /// Frames lost on this edge so far.
    pub fn drops(&self) -> u64 {
        self.tracker.borrow().drops()
    }

    /// Times the producer's numbering restarted (see [`PublisherTrackers::restarts`]).
    pub fn restarts(&self) -> u64 {
        self.tracker.borrow().restarts()
    }

    /// Count `n` frames as lost on this edge (e.g. a join that could not match them).
    pub fn add_drops(&self, n: u64) {
        self.tracker.borrow_mut().add_drops(n);
    }

    /// Samples received so far.
    pub fn received(&self) -> u64 {
        self.received.get()
    }

    /// The wake-up listener (attach it to a WaitSet).
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }

    /// Whether a sample is waiting (for a spinning wait; takes nothing, counts nothing).
    pub fn has_samples(&self) -> bool {
        self.subscriber.has_samples().unwrap_or(false)
    }

    /// Consume pending wake-up events without blocking.
    pub fn drain_events(&self) {
        let _ = self.listener.try_wait(|_| {});
    }

    /// Block until woken or `timeout` passes (bounded wait).
    pub fn wait(&self, timeout: core::time::Duration) {
        let _ = self.listener.timed_wait(|_| {}, timeout);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn h(seq: u64, lost: u64) -> FrameHeader {
        FrameHeader {
            sequence: seq,
            frames_lost_upstream: lost,
            ..Default::default()
        }
    }

    #[test]
    fn frames_lost_before_the_first_one_are_counted_once() {
        // A driver that started after the pipeline; the camera edge's buffer overflowed
        // before its first receive: 0 and 1 are gone.
        let mut camera = PublisherTrackers::new(&[]);
        camera.observe(7, &h(2, 0), None);
        assert_eq!(camera.drops(), 2);
        // A publisher that was there before the subscriber (a stage restarted mid-run):
        // its earlier frames were never ours to lose.
        let mut restarted = PublisherTrackers::new(&[9]);
        restarted.observe(9, &h(500, 0), None);
        assert_eq!(restarted.drops(), 0);
        // A far first number is not a fresh numbering either.
        let mut late = PublisherTrackers::new(&[]);
        late.observe(7, &h(1_000_000, 0), None);
        assert_eq!((late.drops(), late.restarts()), (0, 0));
    }

    #[test]
    fn two_publishers_interleaved_are_tracked_apart() {
        // A driver at 100.. and a second one from 0, alternating: no gap is invented, the
        // second publisher is one restart, and a frame each one lost is counted once.
        let mut t = PublisherTrackers::new(&[1]);
        let mut first_samples = Vec::new();
        for i in 0..10u64 {
            if i != 4 && t.observe(1, &h(100 + i, 0), None) {
                first_samples.push((1, i));
            }
            if i != 7 && t.observe(2, &h(i, 0), None) {
                first_samples.push((2, i));
            }
        }
        // Each publisher's first sample is reported once (the subscriber populates its
        // segment then).
        assert_eq!(first_samples, [(1, 0), (2, 0)]);
        assert_eq!(t.drops(), 2);
        assert_eq!(t.restarts(), 1);
        t.add_drops(3);
        assert_eq!(t.drops(), 5);
    }

    #[test]
    fn a_restarted_stage_loses_the_frames_between_its_predecessor_and_itself() {
        // Downstream of a stage: its samples 0.. carry camera frames 40..=50; it is killed,
        // a new process (publisher 6) resumes with camera frame 58: 51..=57 were lost in
        // the restart, of which 2 were counted upstream meanwhile.
        let mut t = PublisherTrackers::new(&[]);
        for (i, cam) in (40..=50u64).enumerate() {
            t.observe(5, &h(i as u64, 0), Some((cam, 10)));
        }
        assert_eq!(t.drops(), 0);
        t.observe(6, &h(0, 0), Some((58, 12)));
        assert_eq!((t.drops(), t.restarts()), (5, 1));
        // Had the new one's first two samples been overwritten before we took one, they
        // count once (its own numbering), not again in the camera gap: 51..=59 are 9
        // frames, 2 counted upstream, so 7 here (2 of its own, 5 in the restart).
        let mut u = PublisherTrackers::new(&[]);
        u.observe(5, &h(0, 0), Some((50, 10)));
        u.observe(6, &h(2, 0), Some((60, 12)));
        assert_eq!(u.drops(), 7);
    }

    #[test]
    fn more_publishers_than_slots_keep_their_counts() {
        let mut t = PublisherTrackers::new(&[]);
        for p in 0..(TRACKED_PUBLISHERS as u128 + 3) {
            t.observe(p, &h(0, 0), None);
            t.observe(p, &h(2, 0), None); // one lost per publisher
        }
        assert_eq!(t.drops(), TRACKED_PUBLISHERS as u64 + 3);
        assert_eq!(t.restarts(), TRACKED_PUBLISHERS as u64 + 2);
    }

    #[test]
    fn drop_tracker_counts_only_local_losses() {
        let mut t = DropTracker::default();
        t.observe(&h(0, 0));
        t.observe(&h(1, 0));
        t.observe(&h(4, 0)); // 2 and 3 lost here
        assert_eq!(t.drops, 2);
        t.observe(&h(7, 2)); // 5, 6 lost upstream, not here
        assert_eq!(t.drops, 2);
        t.observe(&h(9, 2)); // 8 lost here
        assert_eq!(t.drops, 3);
        t.observe(&h(0, 0)); // producer restarted
        t.observe(&h(1, 0));
        assert_eq!(t.drops, 3);
        assert_eq!(t.restarts, 1);
        t.observe(&h(1, 0)); // the same number again: a new numbering, not a drop
        t.observe(&h(u64::MAX, 0)); // a jump to 2^64 - 1 is not 1.8e19 lost frames
        t.observe(&h(3, 0));
        assert_eq!(t.drops, 3);
        assert_eq!(t.restarts, 4);
    }
}
