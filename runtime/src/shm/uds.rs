//! The patch exchange of contract 3 over a Unix domain socket, for comparison with shared
//! memory: the same `PatchRequest` header and Z, the same `PatchResponse` header and v,
//! as bytes on a `SOCK_STREAM` socket (native endianness, the `#[repr(C)]` layouts).
//!
//! Used by `failpatch bench --scenario shm-roundtrip` (the one round-trip harness: the
//! real sidecar process against this socket's server process); not a supported transport.

use super::wire::{validate_request, PatchRequest, PatchResponse, WIRE_VERSION};
use crate::reb::MAX_ROUTES;
use crate::{Patcher, Reb};
use std::io::{self, IoSlice, Read, Write};
use std::os::unix::net::UnixStream;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Bytes of a `PatchRequest` header on the wire.
pub const REQUEST_HEADER_BYTES: usize = 40;
/// Bytes of a `PatchResponse` header on the wire.
pub const RESPONSE_HEADER_BYTES: usize = 104;
const _: () = assert!(std::mem::size_of::<PatchRequest>() == REQUEST_HEADER_BYTES);
const _: () = assert!(std::mem::size_of::<PatchResponse>() == RESPONSE_HEADER_BYTES);

/// What went wrong in a Unix-socket exchange.
#[derive(Debug, thiserror::Error)]
pub enum UdsError {
    /// The socket failed.
    #[error("unix socket: {0}")]
    Io(#[from] io::Error),
    /// An argument was out of range (rows, buffer lengths, a REB without `action_proj`).
    #[error("{0}")]
    InvalidArgument(String),
    /// The server answered with an error status (an `fp_status` code).
    #[error("the UDS server rejected the request with status {0}")]
    Rejected(i32),
    /// A message that disagrees with its own header or the request.
    #[error("malformed message: {0}")]
    BadMessage(String),
}

/// What one exchange reported: the route applied and the server's compute time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UdsPatch {
    /// The route applied (0 = Null).
    pub route: u32,
    /// The server's time from request received to patch done (validation + patch), ns.
    pub compute_ns: u32,
}

impl UdsPatch {
    /// `compute_ns` as a duration.
    pub fn compute(&self) -> Duration {
        Duration::from_nanos(self.compute_ns.into())
    }
}

/// `v` as bytes. f32 has no padding, and u8 has alignment 1.
fn f32_bytes(v: &[f32]) -> &[u8] {
    // SAFETY: the byte view covers exactly the same initialised memory as `v`.
    unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), std::mem::size_of_val(v)) }
}

/// `v` as mutable bytes; every bit pattern is a valid f32, so any write is sound.
fn f32_bytes_mut(v: &mut [f32]) -> &mut [u8] {
    // SAFETY: as `f32_bytes`, and the unique borrow of `v` is held for the view's lifetime.
    unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr().cast::<u8>(), std::mem::size_of_val(v)) }
}

fn put(buf: &mut [u8], at: usize, bytes: &[u8]) {
    buf[at..at + bytes.len()].copy_from_slice(bytes);
}

fn u32_at(buf: &[u8], at: usize) -> u32 {
    u32::from_ne_bytes(buf[at..at + 4].try_into().expect("the slice is 4 bytes"))
}

fn u64_at(buf: &[u8], at: usize) -> u64 {
    u64::from_ne_bytes(buf[at..at + 8].try_into().expect("the slice is 8 bytes"))
}

/// The request header as its wire bytes.
pub fn encode_request(h: &PatchRequest) -> [u8; REQUEST_HEADER_BYTES] {
    let mut b = [0u8; REQUEST_HEADER_BYTES];
    put(&mut b, 0, &h.version.to_ne_bytes());
    put(&mut b, 4, &h.flags.to_ne_bytes());
    put(&mut b, 8, &h.seq.to_ne_bytes());
    put(&mut b, 16, &h.episode.to_ne_bytes());
    put(&mut b, 24, &h.chunk.to_ne_bytes());
    put(&mut b, 28, &h.step.to_ne_bytes());
    put(&mut b, 32, &h.rows.to_ne_bytes());
    put(&mut b, 36, &h.dim.to_ne_bytes());
    b
}

/// The request header from its wire bytes.
pub fn decode_request(b: &[u8; REQUEST_HEADER_BYTES]) -> PatchRequest {
    PatchRequest {
        version: u32_at(b, 0),
        flags: u32_at(b, 4),
        seq: u64_at(b, 8),
        episode: u64_at(b, 16),
        chunk: u32_at(b, 24),
        step: u32_at(b, 28),
        rows: u32_at(b, 32),
        dim: u32_at(b, 36),
    }
}

/// The response header as its wire bytes.
pub fn encode_response(h: &PatchResponse) -> [u8; RESPONSE_HEADER_BYTES] {
    let mut b = [0u8; RESPONSE_HEADER_BYTES];
    put(&mut b, 0, &h.version.to_ne_bytes());
    put(&mut b, 4, &h.status.to_ne_bytes());
    put(&mut b, 8, &h.seq.to_ne_bytes());
    put(&mut b, 16, &h.route.to_ne_bytes());
    put(&mut b, 20, &h.num_routes.to_ne_bytes());
    for (i, p) in h.probs.iter().enumerate() {
        put(&mut b, 24 + 4 * i, &p.to_ne_bytes());
    }
    put(&mut b, 88, &h.rows.to_ne_bytes());
    put(&mut b, 92, &h.action_dim.to_ne_bytes());
    put(&mut b, 96, &h.flags.to_ne_bytes());
    put(&mut b, 100, &h.compute_ns.to_ne_bytes());
    b
}

/// The response header from its wire bytes.
pub fn decode_response(b: &[u8; RESPONSE_HEADER_BYTES]) -> PatchResponse {
    let mut probs = [0.0f32; MAX_ROUTES];
    for (i, p) in probs.iter_mut().enumerate() {
        *p = f32::from_bits(u32_at(b, 24 + 4 * i));
    }
    PatchResponse {
        version: u32_at(b, 0),
        status: u32_at(b, 4) as i32,
        seq: u64_at(b, 8),
        route: u32_at(b, 16),
        num_routes: u32_at(b, 20),
        probs,
        rows: u32_at(b, 88),
        action_dim: u32_at(b, 92),
        flags: u32_at(b, 96),
        compute_ns: u32_at(b, 100),
    }
}

/// `write_all` for several buffers with as few `writev` calls as the socket allows.
fn write_all_vectored(w: &mut impl Write, mut bufs: &mut [IoSlice<'_>]) -> io::Result<()> {
    while !bufs.is_empty() {
        match w.write_vectored(bufs) {
            Ok(0) => return Err(io::ErrorKind::WriteZero.into()),
            Ok(n) => IoSlice::advance_slices(&mut bufs, n),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

fn elapsed_ns(start: Instant) -> u32 {
    u32::try_from(start.elapsed().as_nanos()).unwrap_or(u32::MAX)
}

/// The sidecar's work behind a stream socket: read header + Z, validate, patch, write
/// header + v. Buffers are sized once; serving does not allocate.
pub struct UdsServer {
    patcher: Patcher,
    hidden_dim: usize,
    action_dim: usize,
    max_rows: usize,
    z: Vec<f32>,
    v: Vec<f32>,
}

impl UdsServer {
    /// A server for requests of up to `max_rows` rows; the REB needs an `action_proj`.
    pub fn new(reb: Arc<Reb>, max_rows: usize) -> Result<Self, UdsError> {
        let dims = reb.dims();
        if !reb.has_action_proj() || max_rows == 0 {
            return Err(UdsError::InvalidArgument(format!(
                "the UDS server needs a REB with action_proj and max_rows >= 1 (max_rows = {max_rows})"
            )));
        }
        let patcher =
            Patcher::new(reb, max_rows).map_err(|e| UdsError::InvalidArgument(e.to_string()))?;
        Ok(Self {
            patcher,
            hidden_dim: dims.hidden_dim,
            action_dim: dims.action_dim,
            max_rows,
            z: vec![0.0; max_rows * dims.hidden_dim],
            v: vec![0.0; max_rows * dims.action_dim],
        })
    }

    /// Serves one client until it disconnects (then `Ok`).
    pub fn serve(&mut self, stream: &mut UnixStream) -> Result<(), UdsError> {
        let (d, a) = (self.hidden_dim, self.action_dim);
        let mut header_bytes = [0u8; REQUEST_HEADER_BYTES];
        loop {
            match stream.read_exact(&mut header_bytes) {
                Ok(()) => {}
                Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(()),
                Err(e) => return Err(e.into()),
            }
            let header = decode_request(&header_bytes);
            // A stream needs the payload length before validation can run; a length the
            // server has no room for ends the connection (the sidecar's static shm sizes
            // refuse it too).
            let len = header.rows as usize * header.dim as usize;
            if len > self.z.len() {
                return Err(UdsError::BadMessage(format!(
                    "request of {len} values exceeds max_rows * d = {}",
                    self.z.len()
                )));
            }
            stream.read_exact(f32_bytes_mut(&mut self.z[..len]))?;

            let start = Instant::now();
            let (z, v, patcher) = (&self.z, &mut self.v, &mut self.patcher);
            let outcome = validate_request(&header, len, d, self.max_rows)
                .map_err(|e| e.status())
                .and_then(|valid| {
                    if valid.return_hidden {
                        // Z' is not part of this exchange.
                        Err(crate::status::fp_status::FP_STATUS_INVALID_ARGUMENT as i32)
                    } else {
                        let rows = valid.rows;
                        patcher
                            .patch(&z[..len], rows, d, Some(&mut v[..rows * a]), None)
                            .map(|info| (rows, info))
                            .map_err(|e| crate::status::patch_status(&e) as i32)
                    }
                });
            let (response, v_len) = match outcome {
                Ok((rows, info)) => (
                    PatchResponse {
                        version: WIRE_VERSION,
                        status: 0,
                        seq: header.seq,
                        route: info.route,
                        num_routes: info.num_routes,
                        probs: info.probs,
                        rows: rows as u32,
                        action_dim: a as u32,
                        flags: 0,
                        compute_ns: elapsed_ns(start),
                    },
                    rows * a,
                ),
                Err(status) => (
                    PatchResponse {
                        version: WIRE_VERSION,
                        status,
                        seq: header.seq,
                        compute_ns: elapsed_ns(start),
                        ..PatchResponse::default()
                    },
                    0,
                ),
            };
            let out_header = encode_response(&response);
            write_all_vectored(
                stream,
                &mut [
                    IoSlice::new(&out_header),
                    IoSlice::new(f32_bytes(&self.v[..v_len])),
                ],
            )?;
        }
    }
}

/// The Unix-socket client: the same request and response as `ShmClient`.
pub struct UdsClient {
    stream: UnixStream,
    seq: u64,
    max_rows: usize,
    dim: usize,
    payload: Vec<u8>,
}

impl UdsClient {
    /// Connects to a [`UdsServer`] at `path`, for requests of up to `max_rows` rows of
    /// `dim` values and replies of up to `max_rows * action_dim` values.
    pub fn connect(
        path: &std::path::Path,
        max_rows: usize,
        dim: usize,
        action_dim: usize,
    ) -> Result<Self, UdsError> {
        Ok(UdsClient {
            stream: UnixStream::connect(path)?,
            seq: 0,
            max_rows,
            dim,
            payload: vec![0u8; max_rows * action_dim * 4],
        })
    }

    /// Sends `rows` x `dim` hidden states and waits for v (`action_out`, `rows * A`).
    pub fn patch(
        &mut self,
        hidden: &[f32],
        rows: usize,
        action_out: &mut [f32],
    ) -> Result<UdsPatch, UdsError> {
        if rows == 0 || rows > self.max_rows || hidden.len() != rows * self.dim {
            return Err(UdsError::InvalidArgument(format!(
                "rows = {rows} (max {}) with {} hidden values of width {}",
                self.max_rows,
                hidden.len(),
                self.dim
            )));
        }
        self.seq += 1;
        let header = encode_request(&PatchRequest {
            version: WIRE_VERSION,
            flags: 0,
            seq: self.seq,
            episode: 0,
            chunk: 0,
            step: 0,
            rows: rows as u32,
            dim: self.dim as u32,
        });
        write_all_vectored(
            &mut self.stream,
            &mut [IoSlice::new(&header), IoSlice::new(f32_bytes(hidden))],
        )?;
        let mut response = [0u8; RESPONSE_HEADER_BYTES];
        self.stream.read_exact(&mut response)?;
        let h = decode_response(&response);
        let len = h.rows as usize * h.action_dim as usize;
        if len * 4 > self.payload.len() {
            return Err(UdsError::BadMessage(format!(
                "response of {len} values is larger than asked for"
            )));
        }
        self.stream.read_exact(&mut self.payload[..len * 4])?;
        if h.version != WIRE_VERSION || h.seq != self.seq {
            return Err(UdsError::BadMessage(format!(
                "response {h:?} does not answer request {}",
                self.seq
            )));
        }
        if h.status != 0 {
            return Err(UdsError::Rejected(h.status));
        }
        if len != action_out.len() {
            return Err(UdsError::BadMessage(format!(
                "response of {len} values, expected {}",
                action_out.len()
            )));
        }
        for (out, b) in action_out.iter_mut().zip(self.payload.chunks_exact(4)) {
            *out = f32::from_ne_bytes(b.try_into().expect("chunks_exact(4) gives 4 bytes"));
        }
        Ok(UdsPatch {
            route: h.route,
            compute_ns: h.compute_ns,
        })
    }
}
