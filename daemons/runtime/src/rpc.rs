//! Request-response services: the map snapshot (optimizer → mapserver) and localization
//! (gateway → optimizer), with their wake-up event services.
//!
//! Owns: opening these two services with the schema attribute and their sizing. Never:
//! answers requests (the daemons do).

use evsbox_schemas::gateway_to_optimizer::{LocalizeReply, LocalizeRequestHeader};
use evsbox_schemas::optimizer_to_mapserver::{MapPoint, MapSnapshotDescriptor, MapSnapshotRequest};
use evsbox_schemas::services::{wakeup_service_name, RequestResponseSpec, LOCALIZE, MAP_SNAPSHOT};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::request_response::{
    RequestResponseOpenError, RequestResponseOpenOrCreateError,
};
use iceoryx2::service::port_factory::{event, request_response};
use iceoryx2::service::service_name::ServiceName;

use crate::ipc::{schema_verifier, ServiceOpenError};

/// The map-snapshot service: request `MapSnapshotRequest`, response header
/// `MapSnapshotDescriptor` with a slice of `MapPoint`.
pub type MapSnapshotService = request_response::PortFactory<
    ipc::Service,
    MapSnapshotRequest,
    (),
    [MapPoint],
    MapSnapshotDescriptor,
>;

/// The localization service: request header `LocalizeRequestHeader` with a gray-image slice,
/// response `LocalizeReply`.
pub type LocalizeService =
    request_response::PortFactory<ipc::Service, [u8], LocalizeRequestHeader, LocalizeReply, ()>;

fn name(spec: &RequestResponseSpec) -> Result<ServiceName, ServiceOpenError> {
    ServiceName::new(spec.name).map_err(|e| ServiceOpenError::Iceoryx2 {
        service: spec.name.to_string(),
        cause: Box::new(e),
    })
}

fn map_error(spec: &RequestResponseSpec, e: RequestResponseOpenOrCreateError) -> ServiceOpenError {
    match e {
        RequestResponseOpenOrCreateError::RequestResponseOpenError(
            RequestResponseOpenError::IncompatibleAttributes
            | RequestResponseOpenError::IncompatibleRequestOrResponseType,
        ) => ServiceOpenError::SchemaMismatch {
            service: spec.name.to_string(),
            ours: evsbox_schemas::version::schema_version_attribute_value(),
        },
        other => ServiceOpenError::Iceoryx2 {
            service: spec.name.to_string(),
            cause: Box::new(other),
        },
    }
}

/// Opens (or creates) the map-snapshot service.
pub fn open_map_snapshot(
    node: &Node<ipc::Service>,
) -> Result<MapSnapshotService, ServiceOpenError> {
    let spec = &MAP_SNAPSHOT;
    node.service_builder(&name(spec)?)
        .request_response::<MapSnapshotRequest, [MapPoint]>()
        .response_user_header::<MapSnapshotDescriptor>()
        .max_clients(spec.max_clients)
        .max_servers(spec.max_servers)
        .max_active_requests_per_client(spec.max_active_requests_per_client)
        .max_nodes(spec.max_clients + spec.max_servers + 2)
        .open_or_create_with_attributes(&schema_verifier())
        .map_err(|e| map_error(spec, e))
}

/// Opens (or creates) the localization service.
pub fn open_localize(node: &Node<ipc::Service>) -> Result<LocalizeService, ServiceOpenError> {
    let spec = &LOCALIZE;
    node.service_builder(&name(spec)?)
        .request_response::<[u8], LocalizeReply>()
        .request_user_header::<LocalizeRequestHeader>()
        .max_clients(spec.max_clients)
        .max_servers(spec.max_servers)
        .max_active_requests_per_client(spec.max_active_requests_per_client)
        .max_nodes(spec.max_clients + spec.max_servers + 2)
        .open_or_create_with_attributes(&schema_verifier())
        .map_err(|e| map_error(spec, e))
}

/// A client of the localization service: a request's image slice starts at VGA size and grows
/// by powers of two as queries need (up to the service's largest image), so that a phone-sized
/// query does not reserve a 12-megapixel buffer.
pub type LocalizeClient =
    iceoryx2::port::client::Client<ipc::Service, [u8], LocalizeRequestHeader, LocalizeReply, ()>;

/// Creates a [`LocalizeClient`].
pub fn localize_client(service: &LocalizeService) -> Result<LocalizeClient, ServiceOpenError> {
    service
        .client_builder()
        .initial_max_slice_len(640 * 480)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(|e| ServiceOpenError::Iceoryx2 {
            service: LOCALIZE.name.to_string(),
            cause: Box::new(e),
        })
}

/// The wake-up event service of a request-response service: clients notify after sending a
/// request so that the server's loop wakes at once.
pub fn open_wakeup(
    node: &Node<ipc::Service>,
    spec: &RequestResponseSpec,
) -> Result<event::PortFactory<ipc::Service>, ServiceOpenError> {
    let wake = wakeup_service_name(spec.name);
    let service_name = ServiceName::new(&wake).map_err(|e| ServiceOpenError::Iceoryx2 {
        service: wake.clone(),
        cause: Box::new(e),
    })?;
    node.service_builder(&service_name)
        .event()
        .max_notifiers(spec.max_clients + 2)
        .max_listeners(spec.max_servers + 2)
        .max_nodes(spec.max_clients + spec.max_servers + 4)
        .open_or_create_with_attributes(&schema_verifier())
        .map_err(|e| ServiceOpenError::Iceoryx2 {
            service: wake,
            cause: Box::new(e),
        })
}
