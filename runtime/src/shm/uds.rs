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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reb::InitOptions;
    use crate::status::fp_status;

    const D: usize = 32;
    const A: usize = 6;
    const ROWS: usize = 5;

    fn reb(action_dim: usize) -> Arc<Reb> {
        let init = InitOptions {
            hidden_dim: D,
            expert_dim: 16,
            num_experts: 3,
            action_dim,
            seed: 11,
            null_bias: 0.0,
            ..InitOptions::default()
        };
        Arc::new(Reb::from_bytes(&init.to_bytes().unwrap()).unwrap())
    }

    fn hidden(seed: u32) -> Vec<f32> {
        (0..ROWS * D)
            .map(|i| ((i as u32).wrapping_mul(2654435761) ^ seed) % 1000)
            .map(|x| x as f32 / 250.0 - 2.0)
            .collect()
    }

    /// A server on one end of a socket pair, on its own thread; its result when the
    /// client side closes.
    fn serve(reb: Arc<Reb>) -> (UnixStream, std::thread::JoinHandle<Result<(), UdsError>>) {
        let (mut server_end, client_end) = UnixStream::pair().unwrap();
        let mut server = UdsServer::new(reb, ROWS).unwrap();
        let thread = std::thread::spawn(move || server.serve(&mut server_end));
        (client_end, thread)
    }

    fn client(stream: UnixStream, dim: usize) -> UdsClient {
        UdsClient {
            stream,
            seq: 0,
            max_rows: ROWS,
            dim,
            payload: vec![0u8; ROWS * A * 4],
        }
    }

    #[test]
    fn headers_round_trip_through_their_wire_bytes() {
        let request = PatchRequest {
            version: WIRE_VERSION,
            flags: 3,
            seq: 0x0102_0304_0506_0708,
            episode: 9,
            chunk: 10,
            step: 11,
            rows: 12,
            dim: 13,
        };
        assert_eq!(decode_request(&encode_request(&request)), request);
        let mut probs = [0.0f32; MAX_ROUTES];
        probs[..4].copy_from_slice(&[0.1, 0.2, 0.3, 0.4]);
        let response = PatchResponse {
            version: WIRE_VERSION,
            status: -7,
            seq: 42,
            route: 3,
            num_routes: 4,
            probs,
            rows: 50,
            action_dim: 32,
            flags: 1,
            compute_ns: 12345,
        };
        assert_eq!(decode_response(&encode_response(&response)), response);
    }

    #[test]
    fn a_round_trip_gives_the_in_process_patch_and_the_server_ends_with_the_client() {
        let reb = reb(A);
        let (stream, server) = serve(reb.clone());
        let mut client = client(stream, D);
        let mut local = Patcher::new(reb, ROWS).unwrap();
        for (seed, rows) in [(1, ROWS), (2, 2), (3, 1)] {
            let z = &hidden(seed)[..rows * D];
            let mut want = vec![0.0f32; rows * A];
            let info = local.patch(z, rows, D, Some(&mut want), None).unwrap();
            let mut got = vec![f32::NAN; rows * A];
            let reply = client.patch(z, rows, &mut got).unwrap();
            assert_eq!(got, want, "seed {seed}: the same patch, bit for bit");
            assert_eq!(reply.route, info.route, "seed {seed}");
            assert!(reply.compute() < Duration::from_secs(1));
        }
        drop(client);
        assert!(
            server.join().unwrap().is_ok(),
            "a client that leaves is not an error"
        );
    }

    #[test]
    fn bad_requests_are_rejected_with_their_status_and_the_connection_survives() {
        let (stream, server) = serve(reb(A));
        let mut client = client(stream, D);
        let mut z = hidden(4);
        z[7] = f32::NAN;
        let mut v = vec![0.0f32; ROWS * A];
        match client.patch(&z, ROWS, &mut v) {
            Err(UdsError::Rejected(s)) => assert_eq!(s, fp_status::FP_STATUS_NON_FINITE as i32),
            other => panic!("NaN hidden states: {other:?}"),
        }
        // The same connection still serves a good request.
        let z = hidden(5);
        client.patch(&z, ROWS, &mut v).unwrap();
        // Client-side checks: rows out of range, a hidden buffer of the wrong length,
        // an output of the wrong length.
        assert!(matches!(
            client.patch(&z, ROWS + 1, &mut v),
            Err(UdsError::InvalidArgument(_))
        ));
        assert!(matches!(
            client.patch(&z[..D], 2, &mut v),
            Err(UdsError::InvalidArgument(_))
        ));
        assert!(matches!(
            client.patch(&z, ROWS, &mut v[..A]),
            Err(UdsError::BadMessage(_))
        ));
        drop(client);
        assert!(server.join().unwrap().is_ok());
    }

    #[test]
    fn a_wrong_width_is_refused_and_an_oversized_request_ends_the_connection() {
        // A client of another width: the server rejects it by status.
        let (stream, server) = serve(reb(A));
        let mut narrow = client(stream, D / 2);
        let z = vec![0.5f32; 2 * D / 2];
        let mut v = vec![0.0f32; 2 * A];
        match narrow.patch(&z, 2, &mut v) {
            Err(UdsError::Rejected(s)) => assert_ne!(s, 0),
            other => panic!("wrong width: {other:?}"),
        }
        drop(narrow);
        assert!(server.join().unwrap().is_ok());
        // More values than the server has room for: it reads no further and ends the
        // connection with a typed error; the client sees the socket close.
        let (stream, server) = serve(reb(A));
        let mut wide = client(stream, 2 * D);
        let z = vec![0.5f32; ROWS * 2 * D];
        let mut v = vec![0.0f32; ROWS * A];
        assert!(matches!(wide.patch(&z, ROWS, &mut v), Err(UdsError::Io(_))));
        assert!(matches!(
            server.join().unwrap(),
            Err(UdsError::BadMessage(_))
        ));
    }

    #[test]
    fn a_server_needs_action_proj_and_rows() {
        assert!(matches!(
            UdsServer::new(reb(0), ROWS),
            Err(UdsError::InvalidArgument(_))
        ));
        assert!(matches!(
            UdsServer::new(reb(A), 0),
            Err(UdsError::InvalidArgument(_))
        ));
    }
}
