//! compassd-host: the host end of the AMR compass module, below the application and above the protocol.
//!
//! * [`link`]: [`DeviceLink`], the request/reply client over any byte transport, and the stream of
//!   [`DeviceEvent`]s (bounded; a lagging consumer loses the oldest events).
//! * [`transport`]: opening the module on a serial port (or pty) or on USB HID, listing and probing devices.
//! * [`writeback`]: writing a parameter image into the module and saying exactly what it holds afterwards.
//!
//! It knows frames and parameter images, not calibrations: the application turns a calibration into a
//! [`compassd_protocol::ParamImage`] and hands it to [`write_image`].

pub mod link;
pub mod transport;
pub mod writeback;

pub use link::{
    BoxedTransport, ByteTransport, Committed, DeviceEvent, DeviceLink, EventReceiver, LinkError,
    Request,
};
pub use transport::{
    open, open_hid, open_serial, Device, FoundDevice, TransportError, TransportSpec,
};
pub use writeback::{verdict, write_image, UnknownCause, Verified, WriteError};
