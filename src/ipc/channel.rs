//! Typed publishers and subscribers: a publish–subscribe service of byte slices with a user header,
//! paired with an event service of the same name for blocking wake-ups.

use super::payload::{CODEC_POSTCARD, MessageHeader, SliceHeader, WireMessage};
use super::{
    CameraFrameHeader, Delivery, Ipc, IpcError, LidarScanHeader, LidarScanView, ObservationHeader,
    PAYLOAD_ALIGNMENT_BYTES, StatusHeader, StopFlag, Svc, now_ns,
};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo, SendError};
use iceoryx2::prelude::{
    Alignment, AllocationStrategy, BackpressureStrategy, PortFactory, ServiceName, ZeroCopySend,
};
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use std::marker::PhantomData;
use std::mem::MaybeUninit;

/// Capacity settings of one service. All processes of an instance use the same (they are compiled
/// in), so opening never fails on a capacity mismatch.
#[derive(Debug, Clone, Copy)]
struct Sizing {
    max_publishers: usize,
    max_subscribers: usize,
    /// Samples queued per subscriber.
    buffer: usize,
    /// Samples a subscriber may hold at once.
    borrowed: usize,
    /// Samples a late subscriber receives on connecting.
    history: usize,
    /// Whether a full subscriber queue drops its oldest sample (newest wins).
    safe_overflow: bool,
}

/// Images and scans: few subscribers (detector, a recorder or overlay tool), a short queue — every
/// queued sample of a 6 MB frame is 6 MB of shared memory.
fn sensor_sizing(delivery: Delivery) -> Sizing {
    Sizing {
        max_publishers: 1,
        max_subscribers: 3,
        buffer: match delivery {
            Delivery::Live => 2,
            // A deeper queue lets replay run ahead of the detector without stalling per frame.
            Delivery::Lossless => 4,
        },
        borrowed: 2,
        history: 0,
        safe_overflow: delivery == Delivery::Live,
    }
}

/// Observations are few and precious: never overwritten, in either mode.
const OBSERVATION_SIZING: Sizing = Sizing {
    max_publishers: 2,
    max_subscribers: 2,
    buffer: 64,
    borrowed: 4,
    history: 0,
    safe_overflow: false,
};

/// Status: latest wins, a late joiner gets the last one.
const STATUS_SIZING: Sizing = Sizing {
    max_publishers: 1,
    max_subscribers: 8,
    buffer: 2,
    borrowed: 2,
    history: 1,
    safe_overflow: true,
};

/// Initial slice size of a message publisher; grows on demand.
const MESSAGE_INITIAL_MAX_LEN_BYTES: usize = 16 * 1024;

fn service_name(service: &'static str) -> Result<ServiceName, IpcError> {
    ServiceName::new(service).map_err(|e| IpcError::ServiceOpen {
        service,
        detail: format!("invalid service name: {e:?}"),
    })
}

fn open_pubsub<H: ZeroCopySend + core::fmt::Debug>(
    ipc: &Ipc,
    service: &'static str,
    sizing: Sizing,
) -> Result<PubSubFactory<Svc, [u8], H>, IpcError> {
    let align = Alignment::new(PAYLOAD_ALIGNMENT_BYTES).ok_or_else(|| IpcError::ServiceOpen {
        service,
        detail: format!("{PAYLOAD_ALIGNMENT_BYTES} is not a valid alignment"),
    })?;
    ipc.node()
        .service_builder(&service_name(service)?)
        .publish_subscribe::<[u8]>()
        .user_header::<H>()
        .payload_alignment(align)
        .enable_safe_overflow(sizing.safe_overflow)
        .history_size(sizing.history)
        .subscriber_max_buffer_size(sizing.buffer)
        .subscriber_max_borrowed_samples(sizing.borrowed)
        .max_publishers(sizing.max_publishers)
        .max_subscribers(sizing.max_subscribers)
        .open_or_create()
        .map_err(|e| IpcError::ServiceOpen {
            service,
            detail: e.to_string(),
        })
}

fn open_event(ipc: &Ipc, service: &'static str) -> Result<EventFactory<Svc>, IpcError> {
    ipc.node()
        .service_builder(&service_name(service)?)
        .event()
        .open_or_create()
        .map_err(|e| IpcError::ServiceOpen {
            service,
            detail: format!("event: {e}"),
        })
}

/// The sending half shared by slice and message publishers.
#[derive(Debug)]
struct Sender<H: ZeroCopySend + core::fmt::Debug> {
    service: &'static str,
    factory: PubSubFactory<Svc, [u8], H>,
    publisher: Publisher<Svc, [u8], H>,
    // Kept so the event service outlives the notifier's use of it.
    _event: EventFactory<Svc>,
    notifier: Notifier<Svc>,
    lossless: bool,
    lossless_timeout: std::time::Duration,
}

impl<H: ZeroCopySend + core::fmt::Debug + Default> Sender<H> {
    fn open(
        ipc: &Ipc,
        service: &'static str,
        sizing: Sizing,
        initial_max_len: usize,
    ) -> Result<Self, IpcError> {
        let factory = open_pubsub::<H>(ipc, service, sizing)?;
        let event = open_event(ipc, service)?;
        let lossless = !sizing.safe_overflow;
        let lossless_timeout = ipc.config().lossless_timeout;
        let port_err = |detail: String| IpcError::Port { service, detail };
        let builder = factory
            .publisher_builder()
            .initial_max_slice_len(initial_max_len.max(1))
            // Grows the data segment when a sensor mode change makes samples larger.
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2);
        let publisher = if lossless {
            let stop: StopFlag = ipc.stop_flag();
            builder
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                // Bounded wait: a stuck or dead subscriber becomes an error, not a hang, and a
                // stop request ends the wait at once.
                .set_backpressure_handler(move |info: &BackpressureInfo| {
                    if stop.is_set() || info.elapsed_time > lossless_timeout {
                        BackpressureAction::DiscardDataAndFail
                    } else {
                        BackpressureAction::Retry
                    }
                })
                .create()
        } else {
            builder
                .backpressure_strategy(BackpressureStrategy::DiscardData)
                .create()
        }
        .map_err(|e| port_err(format!("publisher: {e}")))?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| port_err(format!("notifier: {e}")))?;
        Ok(Self {
            service,
            factory,
            publisher,
            _event: event,
            notifier,
            lossless,
            lossless_timeout,
        })
    }

    fn send_err(&self, e: SendError) -> IpcError {
        match e {
            SendError::UnableToDeliver if self.lossless => IpcError::DeliveryTimeout {
                service: self.service,
                timeout: self.lossless_timeout,
            },
            e => IpcError::Send {
                service: self.service,
                detail: e.to_string(),
            },
        }
    }

    fn notify(&self) -> Result<(), IpcError> {
        self.notifier
            .notify()
            .map(|_| ())
            .map_err(|e| IpcError::Send {
                service: self.service,
                detail: format!("notify: {e}"),
            })
    }

    fn subscriber_count(&self) -> usize {
        self.factory.dynamic_config().number_of_subscribers()
    }
}

/// Pause before resending a sample that reached no connected subscriber (lossless delivery).
const UNCONNECTED_RETRY: std::time::Duration = std::time::Duration::from_millis(1);

/// Publisher of one slice service (camera frames, LiDAR scans).
#[derive(Debug)]
pub struct SlicePublisher<H: SliceHeader> {
    sender: Sender<H>,
    sequence: u64,
}

impl<H: SliceHeader> SlicePublisher<H> {
    fn open(ipc: &Ipc, initial_max_len: usize) -> Result<Self, IpcError> {
        Ok(Self {
            sender: Sender::open(
                ipc,
                H::SERVICE,
                sensor_sizing(ipc.config().delivery),
                initial_max_len,
            )?,
            sequence: 0,
        })
    }

    /// Loans a slice of exactly `len` bytes in shared memory, lets `write` fill the header and the
    /// slice in place (zero copy: a driver converts straight into it), sends it and wakes the
    /// subscribers. The header starts as `H::default()`; after `write` its
    /// [`SliceHeader::payload_len`] must equal `len`, or nothing is sent. If `write` fails nothing
    /// is sent and its error is returned.
    ///
    /// The slice holds whatever an earlier sample left there (it is not zeroed, which would cost
    /// as much as a copy): `write` must write every byte.
    ///
    /// Lossless delivery also covers a subscriber that is registered but has not connected its
    /// side yet (it connects when it first receives): iceoryx2 drops a sample for such a
    /// subscriber without an error once its queue is full, and reports it only as zero recipients.
    /// Then the sample is written and sent again (so `write` may be called more than once), until
    /// it reaches a subscriber, none is registered any more, or the lossless timeout passes.
    pub fn publish_with<E: From<IpcError>>(
        &mut self,
        len: usize,
        mut write: impl FnMut(&mut H, &mut [u8]) -> Result<(), E>,
    ) -> Result<(), E> {
        let started = std::time::Instant::now();
        loop {
            let recipients = self.send_once(len, &mut write)?;
            let s = &self.sender;
            if recipients > 0 || !s.lossless || s.subscriber_count() == 0 {
                break;
            }
            if started.elapsed() > s.lossless_timeout {
                return Err(IpcError::DeliveryTimeout {
                    service: s.service,
                    timeout: s.lossless_timeout,
                }
                .into());
            }
            std::thread::sleep(UNCONNECTED_RETRY);
        }
        self.sequence += 1;
        Ok(())
    }

    /// One loan, write and send; the number of subscribers the sample reached.
    fn send_once<E: From<IpcError>>(
        &mut self,
        len: usize,
        write: &mut impl FnMut(&mut H, &mut [u8]) -> Result<(), E>,
    ) -> Result<usize, E> {
        let s = &self.sender;
        let mut sample = s
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| IpcError::Loan {
                service: s.service,
                len,
                detail: e.to_string(),
            })?;
        *sample.user_header_mut() = H::default();
        let uninit: &mut [MaybeUninit<u8>] = sample.payload_mut();
        // SAFETY: the slice lies in a shared-memory segment mapped from the OS: its bytes are the
        // kernel's zero fill or what an earlier sample wrote, never uninitialised memory of the
        // Rust abstract machine, and `u8` has no invalid bit patterns. Length and pointer are the
        // loaned slice's own.
        let bytes: &mut [u8] = unsafe {
            core::slice::from_raw_parts_mut(uninit.as_mut_ptr().cast::<u8>(), uninit.len())
        };
        let mut header = H::default();
        write(&mut header, bytes)?;
        let described = header.payload_len()?;
        if described != len {
            return Err(IpcError::Malformed {
                service: s.service,
                detail: format!(
                    "publisher wrote a header describing {described} bytes into a {len}-byte slice"
                ),
            }
            .into());
        }
        *sample.user_header_mut() = header;
        // SAFETY: every byte is initialised (see above).
        let sample = unsafe { sample.assume_init() };
        let recipients = sample.send().map_err(|e| s.send_err(e))?;
        s.notify()?;
        Ok(recipients)
    }

    /// Number of samples sent.
    pub fn sent(&self) -> u64 {
        self.sequence
    }

    /// Number of subscribers currently connected to the service (a replay driver waits for the
    /// detector before it starts, so the first frames are not published to no one).
    pub fn subscriber_count(&self) -> usize {
        self.sender.subscriber_count()
    }
}

/// A received slice sample; the shared memory stays borrowed until it is dropped.
#[derive(Debug)]
pub struct SliceSample<H: SliceHeader> {
    sample: Sample<Svc, [u8], H>,
}

impl<H: SliceHeader> SliceSample<H> {
    /// The header.
    pub fn header(&self) -> &H {
        self.sample.user_header()
    }

    /// The slice, already checked to have the length the header describes.
    pub fn bytes(&self) -> &[u8] {
        self.sample.payload()
    }
}

impl SliceSample<CameraFrameHeader> {
    /// The (grey, native) planes.
    pub fn planes(&self) -> Result<(&[u8], &[u8]), IpcError> {
        self.header().split(self.bytes())
    }
}

impl SliceSample<LidarScanHeader> {
    /// The scan's typed arrays.
    pub fn scan(&self) -> Result<LidarScanView<'_>, IpcError> {
        self.header().view(self.bytes())
    }
}

/// The receiving half shared by slice and message subscribers.
#[derive(Debug)]
struct Receiver<H: ZeroCopySend + core::fmt::Debug> {
    service: &'static str,
    _factory: PubSubFactory<Svc, [u8], H>,
    subscriber: Subscriber<Svc, [u8], H>,
    _event: EventFactory<Svc>,
    listener: Listener<Svc>,
}

impl<H: ZeroCopySend + core::fmt::Debug> Receiver<H> {
    fn open(ipc: &Ipc, service: &'static str, sizing: Sizing) -> Result<Self, IpcError> {
        let factory = open_pubsub::<H>(ipc, service, sizing)?;
        let event = open_event(ipc, service)?;
        let port_err = |detail: String| IpcError::Port { service, detail };
        let subscriber = factory
            .subscriber_builder()
            .buffer_size(sizing.buffer)
            .create()
            .map_err(|e| port_err(format!("subscriber: {e}")))?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| port_err(format!("listener: {e}")))?;
        Ok(Self {
            service,
            _factory: factory,
            subscriber,
            _event: event,
            listener,
        })
    }

    fn receive(&self) -> Result<Option<Sample<Svc, [u8], H>>, IpcError> {
        self.subscriber.receive().map_err(|e| IpcError::Receive {
            service: self.service,
            detail: e.to_string(),
        })
    }
}

/// Subscriber of one slice service.
#[derive(Debug)]
pub struct SliceSubscriber<H: SliceHeader> {
    receiver: Receiver<H>,
}

impl<H: SliceHeader> SliceSubscriber<H> {
    fn open(ipc: &Ipc) -> Result<Self, IpcError> {
        Ok(Self {
            receiver: Receiver::open(ipc, H::SERVICE, sensor_sizing(ipc.config().delivery))?,
        })
    }

    /// The next sample, if any, without blocking. A sample whose slice does not match its header is
    /// released and reported as [`IpcError::Malformed`]; the next call returns the one after it.
    pub fn receive(&self) -> Result<Option<SliceSample<H>>, IpcError> {
        let Some(sample) = self.receiver.receive()? else {
            return Ok(None);
        };
        let expected = sample.user_header().payload_len()?;
        let got = sample.payload().len();
        if expected != got {
            return Err(IpcError::Malformed {
                service: H::SERVICE,
                detail: format!("slice is {got} bytes, header describes {expected}"),
            });
        }
        Ok(Some(SliceSample { sample }))
    }

    pub(crate) fn listener(&self) -> &Listener<Svc> {
        &self.receiver.listener
    }
}

/// Publisher of a serde message service (observations, status).
#[derive(Debug)]
pub struct MessagePublisher<T: WireMessage, H: MessageHeader> {
    sender: Sender<H>,
    sequence: u64,
    scratch: Vec<u8>,
    served_subscribers: usize,
    _type: PhantomData<fn(&T)>,
}

impl<T: WireMessage, H: MessageHeader> MessagePublisher<T, H> {
    fn open(ipc: &Ipc, sizing: Sizing) -> Result<Self, IpcError> {
        Ok(Self {
            sender: Sender::open(ipc, H::SERVICE, sizing, MESSAGE_INITIAL_MAX_LEN_BYTES)?,
            sequence: 0,
            scratch: Vec::new(),
            served_subscribers: 0,
            _type: PhantomData,
        })
    }

    /// Encodes `value` (postcard) into a slice of exactly its size, sends it and wakes subscribers.
    pub fn publish(&mut self, value: &T) -> Result<(), IpcError> {
        let service = H::SERVICE;
        self.scratch.clear();
        let encoded =
            postcard::to_extend(value, std::mem::take(&mut self.scratch)).map_err(|e| {
                IpcError::Codec {
                    op: "encoding",
                    service,
                    detail: e.to_string(),
                }
            })?;
        self.scratch = encoded;
        self.publish_encoded()
    }

    fn publish_encoded(&mut self) -> Result<(), IpcError> {
        let s = &self.sender;
        let len = self.scratch.len();
        let sample = s
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| IpcError::Loan {
                service: s.service,
                len,
                detail: e.to_string(),
            })?;
        let mut sample = sample.write_from_slice(&self.scratch);
        *sample.user_header_mut() =
            H::new(CODEC_POSTCARD, T::SCHEMA_VERSION, self.sequence, now_ns());
        sample.send().map_err(|e| s.send_err(e))?;
        s.notify()?;
        self.sequence += 1;
        Ok(())
    }

    /// Hands the history (the latest message, for `Status`) to subscribers that joined since the
    /// last call, and wakes them. iceoryx2 delivers history only when the publisher updates its
    /// connections, which otherwise happens only on the next publish; call this on the
    /// publisher's housekeeping tick. Returns whether new subscribers were served.
    ///
    /// Connections are updated and subscribers woken on every call, not only when the subscriber
    /// count grew: one subscriber leaving and another joining between two ticks leaves the count
    /// unchanged, and the newcomer would never get the history (a second `planecal status` within
    /// one tick reported "no daemon"). The return value is only the count heuristic.
    pub fn serve_late_joiners(&mut self) -> Result<bool, IpcError> {
        let now = self.sender.subscriber_count();
        let joined = now > self.served_subscribers;
        self.served_subscribers = now;
        self.sender
            .publisher
            .update_connections()
            .map_err(|e| IpcError::Send {
                service: H::SERVICE,
                detail: format!("connecting new subscribers: {e}"),
            })?;
        if now > 0 {
            self.sender.notify()?;
        }
        Ok(joined)
    }

    /// Number of messages sent.
    pub fn sent(&self) -> u64 {
        self.sequence
    }

    /// Number of subscribers currently connected.
    pub fn subscriber_count(&self) -> usize {
        self.sender.subscriber_count()
    }
}

/// A decoded message with its metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct ReceivedMessage<T> {
    /// The message.
    pub value: T,
    /// Publisher's counter; gaps mean lost messages (never for observations).
    pub sequence: u64,
    /// Host time of publishing, ns since the unix epoch.
    pub publish_time_ns: u64,
}

/// Subscriber of a serde message service.
#[derive(Debug)]
pub struct MessageSubscriber<T: WireMessage, H: MessageHeader> {
    receiver: Receiver<H>,
    _type: PhantomData<fn() -> T>,
}

impl<T: WireMessage, H: MessageHeader> MessageSubscriber<T, H> {
    fn open(ipc: &Ipc, sizing: Sizing) -> Result<Self, IpcError> {
        Ok(Self {
            receiver: Receiver::open(ipc, H::SERVICE, sizing)?,
            _type: PhantomData,
        })
    }

    /// The next message, if any, without blocking. A message of another codec or schema version,
    /// or one that does not decode, is released and reported as an error.
    pub fn receive(&self) -> Result<Option<ReceivedMessage<T>>, IpcError> {
        let service = H::SERVICE;
        let Some(sample) = self.receiver.receive()? else {
            return Ok(None);
        };
        let h = *sample.user_header();
        if h.codec() != CODEC_POSTCARD || h.schema_version() != T::SCHEMA_VERSION {
            return Err(IpcError::Codec {
                op: "decoding",
                service,
                detail: format!(
                    "codec {} schema v{}, this build reads codec {CODEC_POSTCARD} schema v{}",
                    h.codec(),
                    h.schema_version(),
                    T::SCHEMA_VERSION
                ),
            });
        }
        let value = postcard::from_bytes(sample.payload()).map_err(|e| IpcError::Codec {
            op: "decoding",
            service,
            detail: e.to_string(),
        })?;
        Ok(Some(ReceivedMessage {
            value,
            sequence: h.sequence(),
            publish_time_ns: h.publish_time_ns(),
        }))
    }

    pub(crate) fn listener(&self) -> &Listener<Svc> {
        &self.receiver.listener
    }
}

/// Camera frame publisher.
pub type CameraPublisher = SlicePublisher<CameraFrameHeader>;
/// Camera frame subscriber.
pub type CameraSubscriber = SliceSubscriber<CameraFrameHeader>;
/// LiDAR scan publisher.
pub type LidarPublisher = SlicePublisher<LidarScanHeader>;
/// LiDAR scan subscriber.
pub type LidarSubscriber = SliceSubscriber<LidarScanHeader>;

impl Ipc {
    /// Publisher of camera frames; `initial_max_len` is the slice size of the current camera mode
    /// (larger frames later grow the segment).
    pub fn camera_publisher(&self, initial_max_len: usize) -> Result<CameraPublisher, IpcError> {
        SlicePublisher::open(self, initial_max_len)
    }

    /// Subscriber of camera frames.
    pub fn camera_subscriber(&self) -> Result<CameraSubscriber, IpcError> {
        SliceSubscriber::open(self)
    }

    /// Publisher of LiDAR scans; `initial_max_len` as for [`Ipc::camera_publisher`]
    /// ([`LidarScanHeader::payload_len`] of the sensor mode).
    pub fn lidar_publisher(&self, initial_max_len: usize) -> Result<LidarPublisher, IpcError> {
        SlicePublisher::open(self, initial_max_len)
    }

    /// Subscriber of LiDAR scans.
    pub fn lidar_subscriber(&self) -> Result<LidarSubscriber, IpcError> {
        SliceSubscriber::open(self)
    }

    /// Publisher of observations (never dropped; see [`super::Delivery`]).
    pub fn observation_publisher<T: WireMessage>(
        &self,
    ) -> Result<MessagePublisher<T, ObservationHeader>, IpcError> {
        MessagePublisher::open(self, OBSERVATION_SIZING)
    }

    /// Subscriber of observations.
    pub fn observation_subscriber<T: WireMessage>(
        &self,
    ) -> Result<MessageSubscriber<T, ObservationHeader>, IpcError> {
        MessageSubscriber::open(self, OBSERVATION_SIZING)
    }

    /// Publisher of the solver status (history 1).
    pub fn status_publisher<T: WireMessage>(
        &self,
    ) -> Result<MessagePublisher<T, StatusHeader>, IpcError> {
        MessagePublisher::open(self, STATUS_SIZING)
    }

    /// Subscriber of the solver status; receives the latest one on joining.
    pub fn status_subscriber<T: WireMessage>(
        &self,
    ) -> Result<MessageSubscriber<T, StatusHeader>, IpcError> {
        MessageSubscriber::open(self, STATUS_SIZING)
    }
}
