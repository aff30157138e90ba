//! The schema version: bumped whenever the layout or meaning of any message changes.
//!
//! Owns: the version number and the iceoryx2 service attribute that carries it. Daemons built
//! from different schema versions refuse each other's services with a clear error (the
//! attribute does not match) instead of misreading memory.

/// Version of every layout in this crate. Bump on any change to a `#[repr(C)]` type here.
pub const SCHEMA_VERSION: u32 = 5;

/// iceoryx2 service attribute key under which each service records [`SCHEMA_VERSION`].
pub const SCHEMA_VERSION_ATTRIBUTE: &str = "evsbox.schema_version";

/// [`SCHEMA_VERSION`] as the attribute value string.
pub fn schema_version_attribute_value() -> String {
    SCHEMA_VERSION.to_string()
}
