//! Dynamixel Protocol 2.0: the packet codec, the client over a byte transport, the XM430-W350
//! control table, and the device side of the codec used by the simulator; and Protocol 1.0's ping, to recognise a
//! servo left in 1.0.

pub mod client;
pub mod control_table;
pub mod device;
pub mod packet;
pub mod protocol1;
pub mod setup;
pub mod transport;

pub use client::{Client, ClientConfig, ClientStats, Error, PingInfo, ScanReport};
pub use packet::{Decoder, ErrorByte, ErrorCode, FrameError, Packet, StatusPacket};
pub use transport::Transport;
