//! Blocking wake-ups: a [`Waiter`] wraps an iceoryx2 `WaitSet` (epoll on the listeners of the
//! event services) and runs a process's event loop until a stop.

use super::channel::{MessageSubscriber, SliceSubscriber};
use super::payload::{MessageHeader, SliceHeader, WireMessage};
use super::{Ipc, IpcError, StopFlag, Svc};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::{CallbackProgression, EventId, Node, ServiceName, WaitSet, WaitSetBuilder};
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::waitset::WaitSetRunResult;
use std::time::Duration;

/// The event service every [`Waiter`] of an instance listens on for a stop request.
pub const CONTROL_SERVICE: &str = "planecal/Control";

/// Event id of a stop request on [`CONTROL_SERVICE`].
const STOP_EVENT_ID: usize = 1;

/// Longest time the WaitSet sleeps without checking for a termination signal. A process-directed
/// SIGTERM interrupts `epoll_wait` only if the kernel delivers it to the waiting thread; in a
/// process with other threads it may land elsewhere, and iceoryx2 then only notices it the next
/// time the wait returns. Five checks a second cost nothing measurable and bound the stop delay.
pub const SIGNAL_CHECK_INTERVAL: Duration = Duration::from_millis(200);

mod private {
    pub trait Sealed {
        fn listener(&self) -> &super::Listener<super::Svc>;
    }
}

/// Something a [`Waiter`] can block on: a subscriber of this module.
pub trait WakeSource: private::Sealed {}

impl<H: SliceHeader> private::Sealed for SliceSubscriber<H> {
    fn listener(&self) -> &Listener<Svc> {
        SliceSubscriber::listener(self)
    }
}
impl<H: SliceHeader> WakeSource for SliceSubscriber<H> {}

impl<T: WireMessage, H: MessageHeader> private::Sealed for MessageSubscriber<T, H> {
    fn listener(&self) -> &Listener<Svc> {
        MessageSubscriber::listener(self)
    }
}
impl<T: WireMessage, H: MessageHeader> WakeSource for MessageSubscriber<T, H> {}

/// Why the callback of [`Waiter::run`] is called.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Woken {
    /// Source `i` (index into the `sources` given to `run`) may have samples: receive until `None`.
    /// Also called once per source when `run` starts, for samples that arrived earlier (and a
    /// late joiner's history, which comes without an event).
    Ready(usize),
    /// The housekeeping interval elapsed.
    Tick,
}

/// What the callback of [`Waiter::run`] wants next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Keep waiting.
    Continue,
    /// Return from `run` with [`RunEnd::Stopped`].
    Stop,
}

/// Why [`Waiter::run`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunEnd {
    /// The callback returned [`Flow::Stop`].
    Stopped,
    /// SIGTERM/SIGINT or a control stop event; the [`StopFlag`] is set.
    StopRequested,
}

/// The event loop of one process.
#[derive(Debug)]
pub struct Waiter {
    waitset: WaitSet<Svc>,
    _control: EventFactory<Svc>,
    control: Listener<Svc>,
    stop: StopFlag,
}

/// Listeners on the control service: every process has one in its [`Ipc`] and one per [`Waiter`].
const CONTROL_MAX_LISTENERS: usize = 64;

pub(crate) fn control_service(node: &Node<Svc>) -> Result<EventFactory<Svc>, IpcError> {
    let name = ServiceName::new(CONTROL_SERVICE).map_err(|e| IpcError::ServiceOpen {
        service: CONTROL_SERVICE,
        detail: format!("{e:?}"),
    })?;
    node.service_builder(&name)
        .event()
        .max_listeners(CONTROL_MAX_LISTENERS)
        .open_or_create()
        .map_err(|e| IpcError::ServiceOpen {
            service: CONTROL_SERVICE,
            detail: e.to_string(),
        })
}

fn wait_err(e: impl std::fmt::Display) -> IpcError {
    IpcError::Wait {
        detail: e.to_string(),
    }
}

impl Waiter {
    /// Blocks until an event arrives on any source, the interval elapses, or a stop is requested,
    /// and calls `on_wake` for each; repeats until `on_wake` returns [`Flow::Stop`] or a stop is
    /// requested. Never polls for data: between events the thread sleeps in `epoll_wait`, waking
    /// on its own only every [`SIGNAL_CHECK_INTERVAL`] to look for a termination signal.
    ///
    /// Listener notifications are consumed before `on_wake` is called, so a callback that receives
    /// until `None` never misses a sample (a sample sent after the drain comes with a new event).
    pub fn run(
        &self,
        sources: &[&dyn WakeSource],
        tick: Option<Duration>,
        mut on_wake: impl FnMut(Woken) -> Flow,
    ) -> Result<RunEnd, IpcError> {
        if self.stop.is_set() {
            return Ok(RunEnd::StopRequested);
        }
        let guards = sources
            .iter()
            .map(|s| self.waitset.attach_notification(s.listener()))
            .collect::<Result<Vec<_>, _>>()
            .map_err(wait_err)?;
        let control_guard = self
            .waitset
            .attach_notification(&self.control)
            .map_err(wait_err)?;
        let tick_guard = tick
            .map(|t| self.waitset.attach_interval(t))
            .transpose()
            .map_err(wait_err)?;

        for i in 0..sources.len() {
            if on_wake(Woken::Ready(i)) == Flow::Stop {
                return Ok(RunEnd::Stopped);
            }
        }
        loop {
            let mut end = None;
            let result = self.waitset.wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(&control_guard) {
                        let mut stop = false;
                        drain(&self.control, |event_id| stop |= event_id == STOP_EVENT_ID);
                        if stop {
                            self.stop.set();
                            end = Some(RunEnd::StopRequested);
                            return CallbackProgression::Stop;
                        }
                        return CallbackProgression::Continue;
                    }
                    if let Some(t) = &tick_guard
                        && id.has_event_from(t)
                    {
                        if on_wake(Woken::Tick) == Flow::Stop {
                            end = Some(RunEnd::Stopped);
                            return CallbackProgression::Stop;
                        }
                        return CallbackProgression::Continue;
                    }
                    for (i, (guard, source)) in guards.iter().zip(sources).enumerate() {
                        if id.has_event_from(guard) {
                            drain(source.listener(), |_| {});
                            if on_wake(Woken::Ready(i)) == Flow::Stop {
                                end = Some(RunEnd::Stopped);
                                return CallbackProgression::Stop;
                            }
                        }
                    }
                    CallbackProgression::Continue
                },
                SIGNAL_CHECK_INTERVAL,
            );
            match result.map_err(wait_err)? {
                WaitSetRunResult::TerminationRequest => {
                    tracing::info!("termination requested");
                    self.stop.set();
                    return Ok(RunEnd::StopRequested);
                }
                // A signal interrupted epoll_wait; the next round reports SIGTERM/SIGINT as a
                // termination request, any other signal just resumes the wait.
                WaitSetRunResult::Interrupt => {}
                WaitSetRunResult::StopRequest | WaitSetRunResult::AllEventsHandled => {
                    if let Some(end) = end {
                        return Ok(end);
                    }
                }
            }
        }
    }

    /// The stop flag this waiter sets.
    pub fn stop_flag(&self) -> StopFlag {
        self.stop.clone()
    }
}

/// Consumes all pending notifications of a listener, so the WaitSet does not wake again for them.
fn drain(listener: &Listener<Svc>, mut on_id: impl FnMut(usize)) {
    if let Err(e) = listener.try_wait(|activation| on_id(activation.id.as_value())) {
        tracing::warn!(error = %e, "draining a listener failed");
    }
}

/// Drains a control listener; whether a stop request was among its events.
pub(crate) fn stop_requested(control: &Listener<Svc>) -> bool {
    let mut stop = false;
    drain(control, |event_id| stop |= event_id == STOP_EVENT_ID);
    stop
}

/// Creates a listener on the control service.
pub(crate) fn control_listener(service: &EventFactory<Svc>) -> Result<Listener<Svc>, IpcError> {
    service
        .listener_builder()
        .create()
        .map_err(|e| IpcError::Port {
            service: CONTROL_SERVICE,
            detail: e.to_string(),
        })
}

/// Sends stop requests to every [`Waiter`] of the instance.
#[derive(Debug)]
pub struct StopSender {
    _control: EventFactory<Svc>,
    notifier: Notifier<Svc>,
}

impl StopSender {
    /// Asks every process of the instance to stop.
    pub fn send(&self) -> Result<(), IpcError> {
        self.notifier
            .notify_with_custom_event_id(EventId::new(STOP_EVENT_ID))
            .map(|_| ())
            .map_err(|e| IpcError::Send {
                service: CONTROL_SERVICE,
                detail: e.to_string(),
            })
    }
}

impl Ipc {
    /// The event loop of this process. It also listens for control stop requests.
    pub fn waiter(&self) -> Result<Waiter, IpcError> {
        let waitset = WaitSetBuilder::new().create::<Svc>().map_err(wait_err)?;
        let control_service = control_service(self.node())?;
        let control = control_listener(&control_service)?;
        Ok(Waiter {
            waitset,
            _control: control_service,
            control,
            stop: self.stop_flag(),
        })
    }

    /// A sender of stop requests to all processes of the instance (the supervisor's).
    pub fn stop_sender(&self) -> Result<StopSender, IpcError> {
        let control_service = control_service(self.node())?;
        let notifier = control_service
            .notifier_builder()
            .create()
            .map_err(|e| IpcError::Port {
                service: CONTROL_SERVICE,
                detail: e.to_string(),
            })?;
        Ok(StopSender {
            _control: control_service,
            notifier,
        })
    }
}
