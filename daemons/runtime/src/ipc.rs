//! iceoryx2 wiring: the node, and typed ports built from the service specs in
//! `evsbox-schemas`, each carrying the schema version as a service attribute.
//!
//! Owns: node creation (with the domain prefix and dead-node clean-up), opening services,
//! the data+wake-up pairing of every publish-subscribe service, and receive-side sequence
//! checks. Never: blocks a producer on a slow consumer (services overwrite the oldest sample,
//! the consumer counts the gap).

use std::cell::Cell;
use std::fmt::Debug;

use evsbox_schemas::message_header::{Message, MessageCheckError};
use evsbox_schemas::services::{wakeup_service_name, PubSubSpec};
use evsbox_schemas::version::{schema_version_attribute_value, SCHEMA_VERSION_ATTRIBUTE};
use evsbox_schemas::ZeroCopySend;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::publish_subscribe;

use crate::config::EvsboxConfig;

/// The embedded iceoryx2 settings (`config/iceoryx2.toml`).
pub const EMBEDDED_ICEORYX2_CONFIG: &str = include_str!("../../../config/iceoryx2.toml");

/// iceoryx2's error, kept as the source of ours (its own type varies by call).
pub type Cause = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Why the node could not be created.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    /// The iceoryx2 config file is unreadable or invalid.
    #[error("iceoryx2 config {origin}: {message}")]
    Iceoryx2Config {
        /// file or "embedded"
        origin: String,
        /// explanation
        message: String,
    },
    /// iceoryx2 refused to create the node.
    #[error("cannot create iceoryx2 node {name}: {cause}; check permissions of the iceoryx2 root path (default /tmp/iceoryx2) and that all evsbox daemons run as one user")]
    Create {
        /// node name
        name: String,
        /// iceoryx2's reason
        #[source]
        cause: Cause,
    },
}

/// Why a service could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum ServiceOpenError {
    /// A peer built from another evsbox release created the service.
    #[error("service {service} was created with another evsbox schema version (this build: {SCHEMA_VERSION_ATTRIBUTE}={ours}); stop all evsbox daemons and start them from one release")]
    SchemaMismatch {
        /// service name
        service: String,
        /// our schema version
        ours: String,
    },
    /// Any other iceoryx2 failure.
    #[error("cannot open service {service}: {cause}")]
    Iceoryx2 {
        /// service name
        service: String,
        /// iceoryx2's reason
        #[source]
        cause: Cause,
    },
}

/// Why a port could not be created or used.
#[derive(Debug, thiserror::Error)]
pub enum PortError {
    /// Creating a publisher, subscriber, notifier or listener failed.
    #[error("cannot create {port} on {service}: {cause}")]
    Create {
        /// kind of port
        port: &'static str,
        /// service name
        service: String,
        /// iceoryx2's reason
        #[source]
        cause: Cause,
    },
    /// Loaning, sending or receiving failed.
    #[error("{operation} on {service} failed: {cause}")]
    Io {
        /// what was attempted
        operation: &'static str,
        /// service name
        service: String,
        /// iceoryx2's reason
        #[source]
        cause: Cause,
    },
    /// A payload larger than the service allows.
    #[error("{len} elements exceed the {max} that {service} allows")]
    TooLarge {
        /// requested
        len: usize,
        /// allowed
        max: usize,
        /// service name
        service: String,
    },
}

/// Loads the iceoryx2 config for `config`'s domain.
pub fn iceoryx2_config(config: &EvsboxConfig) -> Result<iceoryx2::config::Config, NodeError> {
    let (origin, text) = match &config.runtime.iceoryx2_config {
        None => ("embedded".to_string(), EMBEDDED_ICEORYX2_CONFIG.to_string()),
        Some(path) => {
            let origin = path.display().to_string();
            let text = std::fs::read_to_string(path).map_err(|e| NodeError::Iceoryx2Config {
                origin: origin.clone(),
                message: e.to_string(),
            })?;
            (origin, text)
        }
    };
    let mut iox: iceoryx2::config::Config =
        toml::from_str(&text).map_err(|e: toml::de::Error| NodeError::Iceoryx2Config {
            origin: origin.clone(),
            message: e.to_string(),
        })?;
    let prefix = format!("evsbox_{}_", config.runtime.domain);
    iox.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|e| NodeError::Iceoryx2Config {
            origin,
            message: format!("domain gives an invalid file prefix {prefix:?}: {e:?}"),
        })?;
    Ok(iox)
}

/// Creates the daemon's node and removes what dead peers left behind.
pub fn create_node(config: &EvsboxConfig, name: &str) -> Result<Node<ipc::Service>, NodeError> {
    let iox = iceoryx2_config(config)?;
    let node_name = NodeName::new(name).map_err(|e| NodeError::Create {
        name: name.to_string(),
        cause: Box::new(e),
    })?;
    // Signals are handled by evsbox itself (WaitSet and Node::wait report them), so iceoryx2's
    // default handler stays on: it turns SIGTERM/SIGINT into a termination request.
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&iox)
        .create::<ipc::Service>()
        .map_err(|e| NodeError::Create {
            name: name.to_string(),
            cause: Box::new(e),
        })?;
    let cleanup = node.try_cleanup_dead_nodes();
    if cleanup.cleanups > 0 || cleanup.failed_cleanups > 0 {
        tracing::info!(
            cleaned = cleanup.cleanups,
            failed = cleanup.failed_cleanups,
            "removed resources of dead nodes"
        );
    }
    Ok(node)
}

fn schema_key() -> AttributeKey {
    // Invariant: the key is a non-empty ASCII constant well under the attribute key capacity.
    AttributeKey::new(SCHEMA_VERSION_ATTRIBUTE.as_bytes()).expect("valid attribute key constant")
}

fn schema_value() -> AttributeValue {
    // Invariant: a decimal number is a valid, short attribute value.
    AttributeValue::new(schema_version_attribute_value().as_bytes()).expect("valid attribute value")
}

/// The verifier every evsbox service is opened with: it must carry our schema version.
pub fn schema_verifier() -> AttributeVerifier {
    // Invariant: one attribute is far below iceoryx2's maximum number of attributes.
    AttributeVerifier::new()
        .require(&schema_key(), &schema_value())
        .expect("one attribute fits")
}

/// The attributes a service is created with when the test suite wants to pose as another
/// release (`version` instead of ours).
pub fn schema_attributes_for_version(version: &str) -> AttributeSpecifier {
    // Invariant: as in schema_verifier.
    AttributeSpecifier::new()
        .define(
            &schema_key(),
            &AttributeValue::new(version.as_bytes()).expect("valid attribute value"),
        )
        .expect("one attribute fits")
}

fn service_name(name: &str) -> Result<ServiceName, ServiceOpenError> {
    ServiceName::new(name).map_err(|e| ServiceOpenError::Iceoryx2 {
        service: name.to_string(),
        cause: Box::new(e),
    })
}

fn map_open_error(service: &str, err: PublishSubscribeOpenOrCreateError) -> ServiceOpenError {
    use PublishSubscribeOpenError as O;
    match err {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            O::IncompatibleAttributes | O::IncompatibleTypes,
        ) => ServiceOpenError::SchemaMismatch {
            service: service.to_string(),
            ours: schema_version_attribute_value(),
        },
        other => ServiceOpenError::Iceoryx2 {
            service: service.to_string(),
            cause: Box::new(other),
        },
    }
}

/// Applies a [`PubSubSpec`]'s sizing to a publish-subscribe builder (a macro because the
/// builder's bounds differ between slice and fixed payloads).
macro_rules! with_spec {
    ($builder:expr, $spec:expr) => {
        $builder
            .max_publishers($spec.max_publishers)
            .max_subscribers($spec.max_subscribers)
            .subscriber_max_buffer_size($spec.subscriber_buffer)
            .subscriber_max_borrowed_samples($spec.subscriber_borrowed)
            .history_size($spec.history)
            .enable_safe_overflow($spec.safe_overflow)
            .max_nodes($spec.max_publishers + $spec.max_subscribers + 4)
    };
}

/// Opens (or creates) a service whose samples are a user header `H` plus a slice of `P`.
pub fn open_slice_service<P, H>(
    node: &Node<ipc::Service>,
    spec: &PubSubSpec,
) -> Result<publish_subscribe::PortFactory<ipc::Service, [P], H>, ServiceOpenError>
where
    P: Debug + ZeroCopySend + 'static,
    H: Debug + ZeroCopySend + 'static,
{
    let builder = node
        .service_builder(&service_name(spec.name)?)
        .publish_subscribe::<[P]>()
        .user_header::<H>();
    with_spec!(builder, spec)
        .open_or_create_with_attributes(&schema_verifier())
        .map_err(|e| map_open_error(spec.name, e))
}

/// Opens (or creates) a service whose samples are one fixed-size `T`.
pub fn open_fixed_service<T>(
    node: &Node<ipc::Service>,
    spec: &PubSubSpec,
) -> Result<publish_subscribe::PortFactory<ipc::Service, T, ()>, ServiceOpenError>
where
    T: Debug + ZeroCopySend + 'static,
{
    let builder = node
        .service_builder(&service_name(spec.name)?)
        .publish_subscribe::<T>();
    with_spec!(builder, spec)
        .open_or_create_with_attributes(&schema_verifier())
        .map_err(|e| map_open_error(spec.name, e))
}

fn wakeup_service(
    node: &Node<ipc::Service>,
    spec: &PubSubSpec,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, ServiceOpenError> {
    let name = wakeup_service_name(spec.name);
    node.service_builder(&service_name(&name)?)
        .event()
        .max_notifiers(spec.max_publishers + 2)
        .max_listeners(spec.max_subscribers + 2)
        .max_nodes(spec.max_publishers + spec.max_subscribers + 4)
        .open_or_create_with_attributes(&schema_verifier())
        .map_err(|e| ServiceOpenError::Iceoryx2 {
            service: name,
            cause: Box::new(e),
        })
}

fn create_error(port: &'static str, spec: &PubSubSpec, cause: impl Into<Cause>) -> PortError {
    PortError::Create {
        port,
        service: spec.name.to_string(),
        cause: cause.into(),
    }
}

fn io_error(operation: &'static str, spec: &PubSubSpec, cause: impl Into<Cause>) -> PortError {
    PortError::Io {
        operation,
        service: spec.name.to_string(),
        cause: cause.into(),
    }
}

/// Either an open failure or a port failure.
#[derive(Debug, thiserror::Error)]
pub enum OpenPortError {
    /// The service could not be opened.
    #[error(transparent)]
    Service(#[from] ServiceOpenError),
    /// The port could not be created.
    #[error(transparent)]
    Port(#[from] PortError),
}

/// Producer side of a slice service: publisher plus wake-up notifier.
pub struct Outbox<P: Debug + ZeroCopySend + 'static, H: Debug + ZeroCopySend + 'static> {
    spec: PubSubSpec,
    publisher: Publisher<ipc::Service, [P], H>,
    notifier: Notifier<ipc::Service>,
    sequence: u64,
    /// Samples that could not be loaned or sent (the sample is dropped, never blocks).
    pub failed_sends: u64,
}

impl<P, H> Outbox<P, H>
where
    P: Debug + ZeroCopySend + Copy + Default + 'static,
    H: Debug + ZeroCopySend + Message + Default + 'static,
{
    /// Opens the service of `spec` and creates the producer ports.
    pub fn open(node: &Node<ipc::Service>, spec: &PubSubSpec) -> Result<Self, OpenPortError> {
        let service = open_slice_service::<P, H>(node, spec)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(spec.max_elements)
            .max_loaned_samples(spec.publisher_loans)
            .create()
            .map_err(|e| create_error("publisher", spec, e))?;
        let notifier = wakeup_service(node, spec)?
            .notifier_builder()
            .create()
            .map_err(|e| create_error("notifier", spec, e))?;
        Ok(Self {
            spec: *spec,
            publisher,
            notifier,
            sequence: 0,
            failed_sends: 0,
        })
    }

    /// Publishes `header` (stamped here with kind, sequence and time) with `len` elements
    /// written by `fill` into the shared-memory slice, then wakes subscribers.
    pub fn send_with(
        &mut self,
        mut header: H,
        len: usize,
        fill: impl FnOnce(&mut [P]),
    ) -> Result<(), PortError> {
        if len > self.spec.max_elements {
            self.failed_sends += 1;
            return Err(PortError::TooLarge {
                len,
                max: self.spec.max_elements,
                service: self.spec.name.to_string(),
            });
        }
        let mut sample = match self.publisher.loan_slice_uninit(len) {
            Ok(s) => s,
            Err(e) => {
                self.failed_sends += 1;
                return Err(io_error("loan", &self.spec, e));
            }
        };
        *header.message_header_mut() =
            evsbox_schemas::message_header::MessageHeader::new(H::KIND, self.sequence);
        *sample.user_header_mut() = header;
        let mut sample = sample.write_from_fn(|_| P::default());
        fill(sample.payload_mut());
        self.sequence += 1;
        if let Err(e) = sample.send() {
            self.failed_sends += 1;
            return Err(io_error("send", &self.spec, e));
        }
        let _ = self.notifier.notify();
        Ok(())
    }

    /// Publishes `header` with a copy of `elements` (one memcpy into shared memory).
    pub fn send_copy(&mut self, mut header: H, elements: &[P]) -> Result<(), PortError> {
        if elements.len() > self.spec.max_elements {
            self.failed_sends += 1;
            return Err(PortError::TooLarge {
                len: elements.len(),
                max: self.spec.max_elements,
                service: self.spec.name.to_string(),
            });
        }
        let mut sample = match self.publisher.loan_slice_uninit(elements.len()) {
            Ok(s) => s,
            Err(e) => {
                self.failed_sends += 1;
                return Err(io_error("loan", &self.spec, e));
            }
        };
        *header.message_header_mut() =
            evsbox_schemas::message_header::MessageHeader::new(H::KIND, self.sequence);
        *sample.user_header_mut() = header;
        let sample = sample.write_from_slice(elements);
        self.sequence += 1;
        if let Err(e) = sample.send() {
            self.failed_sends += 1;
            return Err(io_error("send", &self.spec, e));
        }
        let _ = self.notifier.notify();
        Ok(())
    }

    /// Messages published so far.
    pub fn sent(&self) -> u64 {
        self.sequence
    }
}

/// Sequence bookkeeping of a consumer: counts gaps (samples overwritten for this slow
/// consumer, or lost) and producer restarts.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct SequenceTracker {
    last: Option<u64>,
    /// Messages skipped between consecutive received ones.
    pub missed: u64,
    /// Times the sequence started again (a producer restarted).
    pub restarts: u64,
}

impl SequenceTracker {
    /// Accounts for a received sequence number.
    pub fn observe(&mut self, sequence: u64) {
        match self.last {
            Some(last) if sequence > last => self.missed += sequence - last - 1,
            Some(_) => self.restarts += 1,
            None => {}
        }
        self.last = Some(sequence);
    }
}

/// Consumer side of a slice service: subscriber plus wake-up listener.
pub struct Inbox<P: Debug + ZeroCopySend + 'static, H: Debug + ZeroCopySend + 'static> {
    spec: PubSubSpec,
    subscriber: Subscriber<ipc::Service, [P], H>,
    listener: Listener<ipc::Service>,
    sequence: Cell<SequenceTracker>,
    rejected: Cell<u64>,
    received: Cell<u64>,
}

impl<P, H> Inbox<P, H>
where
    P: Debug + ZeroCopySend + 'static,
    H: Debug + ZeroCopySend + Message + 'static,
{
    /// Opens the service of `spec` and creates the consumer ports.
    pub fn open(node: &Node<ipc::Service>, spec: &PubSubSpec) -> Result<Self, OpenPortError> {
        let service = open_slice_service::<P, H>(node, spec)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(spec.subscriber_buffer)
            .create()
            .map_err(|e| create_error("subscriber", spec, e))?;
        let listener = wakeup_service(node, spec)?
            .listener_builder()
            .create()
            .map_err(|e| create_error("listener", spec, e))?;
        Ok(Self {
            spec: *spec,
            subscriber,
            listener,
            sequence: Cell::new(SequenceTracker::default()),
            rejected: Cell::new(0),
            received: Cell::new(0),
        })
    }

    /// Gaps and restarts seen so far.
    pub fn sequence(&self) -> SequenceTracker {
        self.sequence.get()
    }

    /// Messages refused because of their header (other schema version or kind).
    pub fn rejected(&self) -> u64 {
        self.rejected.get()
    }

    /// Messages accepted so far.
    pub fn received(&self) -> u64 {
        self.received.get()
    }

    /// The wake-up listener, to attach to the daemon's event loop.
    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// Hands every waiting message to `handle`; returns how many were accepted. Messages with
    /// a bad header are counted in `rejected` and reported through `on_reject`.
    pub fn drain(
        &self,
        mut handle: impl FnMut(&H, &[P]),
        mut on_reject: impl FnMut(MessageCheckError),
    ) -> Result<usize, PortError> {
        // Consume the wake-up tokens first so that a notification arriving while we drain
        // wakes us again instead of being lost.
        let _ = self.listener.try_wait(|_| {});
        let mut accepted = 0;
        loop {
            let sample = match self.subscriber.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => return Err(io_error("receive", &self.spec, e)),
            };
            let header = sample.user_header();
            if let Err(e) = header.message_header().check(H::KIND) {
                self.rejected.set(self.rejected.get() + 1);
                on_reject(e);
                continue;
            }
            let mut sequence = self.sequence.get();
            sequence.observe(header.message_header().sequence);
            self.sequence.set(sequence);
            self.received.set(self.received.get() + 1);
            accepted += 1;
            handle(header, sample.payload());
        }
        Ok(accepted)
    }
}

/// Producer of a fixed-size message `T` (no wake-up: fixed messages are polled at the loop
/// tick or read with history, e.g. heartbeats).
pub struct FixedOutbox<T: Debug + ZeroCopySend + 'static> {
    spec: PubSubSpec,
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    sequence: u64,
}

impl<T: Debug + ZeroCopySend + Message + Copy + 'static> FixedOutbox<T> {
    /// Opens the service of `spec` and creates the producer port.
    pub fn open(node: &Node<ipc::Service>, spec: &PubSubSpec) -> Result<Self, OpenPortError> {
        let service = open_fixed_service::<T>(node, spec)?;
        let publisher = service
            .publisher_builder()
            .max_loaned_samples(spec.publisher_loans)
            .create()
            .map_err(|e| create_error("publisher", spec, e))?;
        let notifier = wakeup_service(node, spec)?
            .notifier_builder()
            .create()
            .map_err(|e| create_error("notifier", spec, e))?;
        Ok(Self {
            spec: *spec,
            publisher,
            notifier,
            sequence: 0,
        })
    }

    /// Stamps and publishes `value`, then wakes subscribers.
    pub fn send(&mut self, mut value: T) -> Result<(), PortError> {
        *value.message_header_mut() =
            evsbox_schemas::message_header::MessageHeader::new(T::KIND, self.sequence);
        self.sequence += 1;
        self.publisher
            .send_copy(value)
            .map_err(|e| io_error("send", &self.spec, e))?;
        let _ = self.notifier.notify();
        Ok(())
    }
}

/// Consumer of a fixed-size message `T`.
pub struct FixedInbox<T: Debug + ZeroCopySend + 'static> {
    spec: PubSubSpec,
    subscriber: Subscriber<ipc::Service, T, ()>,
    listener: Listener<ipc::Service>,
    rejected: Cell<u64>,
}

impl<T: Debug + ZeroCopySend + Message + Copy + 'static> FixedInbox<T> {
    /// Opens the service of `spec`; `history` asks for that many past samples per publisher.
    pub fn open(
        node: &Node<ipc::Service>,
        spec: &PubSubSpec,
        history: usize,
    ) -> Result<Self, OpenPortError> {
        let service = open_fixed_service::<T>(node, spec)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(spec.subscriber_buffer)
            .history_request(history.min(spec.history))
            .create()
            .map_err(|e| create_error("subscriber", spec, e))?;
        let listener = wakeup_service(node, spec)?
            .listener_builder()
            .create()
            .map_err(|e| create_error("listener", spec, e))?;
        Ok(Self {
            spec: *spec,
            subscriber,
            listener,
            rejected: Cell::new(0),
        })
    }

    /// Messages refused because of their header.
    pub fn rejected(&self) -> u64 {
        self.rejected.get()
    }

    /// The wake-up listener.
    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// Hands every waiting message to `handle`; returns how many were accepted.
    pub fn drain(&self, mut handle: impl FnMut(&T)) -> Result<usize, PortError> {
        let _ = self.listener.try_wait(|_| {});
        let mut accepted = 0;
        loop {
            let sample = match self.subscriber.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => return Err(io_error("receive", &self.spec, e)),
            };
            let value: &T = sample.payload();
            if value.message_header().check(T::KIND).is_err() {
                self.rejected.set(self.rejected.get() + 1);
                continue;
            }
            accepted += 1;
            handle(value);
        }
        Ok(accepted)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_tracker_counts_gaps_and_restarts() {
        let mut t = SequenceTracker::default();
        for s in [0, 1, 2, 5, 6, 0, 1] {
            t.observe(s);
        }
        assert_eq!((t.missed, t.restarts), (2, 1));
    }

    #[test]
    fn embedded_iceoryx2_config_parses_with_domain_prefix() {
        let config =
            EvsboxConfig::from_overlay("t", Some("[runtime]\ndomain = \"unit_x\"\n")).unwrap();
        let iox = iceoryx2_config(&config).unwrap();
        assert_eq!(iox.global.prefix.to_string(), "evsbox_unit_x_");
    }
}
