//! The live event camera over USB: EVK4-class Prophesee-compatible boards speaking the
//! "Treuzell" protocol (`event-camera.md` §6). Register access goes through bulk command
//! frames behind [`CommandTransport`], so tests drive the same code with a scripted
//! [`fake_board::FakeBoard`] that checks every frame sent and replies as a board does.
//!
//! Owns: device discovery, the command protocol, sensor bring-up, bulk data streaming and
//! reconnection. Never: decodes events (the codecs do), or blocks the data path on a consumer
//! (full queues drop buffers and count them).

pub mod async_bulk;
pub mod evk4;
pub mod fake_board;
pub mod live;
pub mod rusb_device;
pub mod treuzell;

/// USB vendor/product ids of Treuzell boards (OpenEB's psee plugin).
pub const KNOWN_DEVICES: [(u16, u16, &str); 4] = [
    (0x04b4, 0x00f5, "Prophesee EVK4"),
    (0x04b4, 0x00f4, "Prophesee EVK3/EVK4"),
    (0x03fd, 0x5832, "Prophesee EVKv2 / test board"),
    (0x1fc9, 0x5838, "Treuzell board"),
];
/// Interface claimed on the board.
pub const INTERFACE: u8 = 0;
/// Command frames out.
pub const ENDPOINT_COMMAND_OUT: u8 = 0x02;
/// Replies in.
pub const ENDPOINT_RESPONSE_IN: u8 = 0x82;
/// Event data in.
pub const ENDPOINT_DATA_IN: u8 = 0x81;

/// What went wrong talking to the camera.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum UsbError {
    /// No known board is connected.
    #[error("no Prophesee-compatible event camera found (looked for {looked_for}); check the cable and `lsusb`")]
    NotFound {
        /// ids looked for
        looked_for: String,
    },
    /// The board went away (unplugged or reset).
    #[error("the event camera was disconnected")]
    NoDevice,
    /// Permissions.
    #[error("no permission to open the event camera: install deploy/udev rules (group evsbox) or run as root ({0})")]
    Access(String),
    /// A transfer timed out.
    #[error("USB {0} timed out")]
    Timeout(&'static str),
    /// The board answered something that is not a valid reply.
    #[error("protocol error: {0}")]
    Protocol(String),
    /// The board refused a command.
    #[error("the board refused command {property:#010x} (reply {reply:#010x}{})", if *.reply == 0x8000_0000 { ": unknown command" } else { "" })]
    CommandFailed {
        /// property sent
        property: u32,
        /// property field of the reply
        reply: u32,
    },
    /// Any other libusb error.
    #[error("USB error: {0}")]
    Usb(String),
}

/// The command channel of a board: one frame out, one reply in.
pub trait CommandTransport {
    /// Sends one command frame.
    fn send(&mut self, frame: &[u8]) -> Result<(), UsbError>;
    /// Receives one reply frame into `buf`; returns its length.
    fn receive(&mut self, buf: &mut [u8]) -> Result<usize, UsbError>;
}
