//! The action-chunk service (contract 3, publish-subscribe, default `failpatch/actions`):
//! every chunk the runtime produces, with its [`ActionChunk`] header.

use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use super::wire::{ActionChunk, WIRE_VERSION};
use super::{ipc_error, ShmError};

/// How often [`ChunkSubscriber::receive`] looks for a sample while it waits.
const POLL_INTERVAL: Duration = Duration::from_micros(500);

/// What a publisher needs besides the actions; `seq` and `version` are filled in.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PublishedChunk {
    /// Episode id.
    pub episode: u64,
    /// Chunk index within the episode.
    pub chunk: u32,
    /// Rows the controller executes before replanning.
    pub n_exec: u32,
    /// Route per denoising step (255 past the last step).
    pub routes: [u8; 16],
    /// CLOCK_MONOTONIC ns of the observation.
    pub t_obs_ns: u64,
    /// CLOCK_MONOTONIC ns when the chunk was ready.
    pub t_ready_ns: u64,
}

/// Routes per denoising step as [`ActionChunk::routes`] carries them: one byte per step,
/// 255 past the last step (and for a route above 254, which no REB has).
pub fn routes_field(routes: &[u32]) -> [u8; 16] {
    let mut out = [u8::MAX; 16];
    for (o, &r) in out.iter_mut().zip(routes) {
        *o = u8::try_from(r).unwrap_or(u8::MAX);
    }
    out
}

/// Publishes chunks of `rows x action_dim` actions.
pub struct ChunkPublisher {
    publisher: Publisher<ipc::Service, [f32], ActionChunk>,
    service: String,
    rows: usize,
    action_dim: usize,
    seq: u64,
    _node: Node<ipc::Service>,
}

impl ChunkPublisher {
    /// Opens (or creates) the action-chunk service for chunks of `rows x action_dim`.
    pub fn open(service: &str, rows: usize, action_dim: usize) -> Result<Self, ShmError> {
        if rows == 0 || action_dim == 0 {
            return Err(ShmError::InvalidArgument(format!(
                "rows ({rows}) and action_dim ({action_dim}) must be at least 1"
            )));
        }
        let node = super::create_node("failpatch-chunks")?;
        let publisher = node
            .service_builder(&super::service_name(service)?)
            .publish_subscribe::<[f32]>()
            .user_header::<ActionChunk>()
            .open_or_create()
            .map_err(|e| ipc_error("open the action-chunk service", service, e))?
            .publisher_builder()
            .initial_max_slice_len(rows * action_dim)
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(|e| ipc_error("create the chunk publisher", service, e))?;
        Ok(ChunkPublisher {
            publisher,
            service: service.to_string(),
            rows,
            action_dim,
            seq: 0,
            _node: node,
        })
    }

    /// Publishes one chunk (`rows * action_dim` values, row-major); returns its `seq`.
    pub fn publish(&mut self, meta: &PublishedChunk, actions: &[f32]) -> Result<u64, ShmError> {
        if actions.len() != self.rows * self.action_dim {
            return Err(ShmError::InvalidArgument(format!(
                "chunk holds {} values, expected rows * action_dim = {}",
                actions.len(),
                self.rows * self.action_dim
            )));
        }
        let seq = self.seq;
        let mut sample = self
            .publisher
            .loan_slice_uninit(actions.len())
            .map_err(|e| ipc_error("loan a chunk sample", &self.service, e))?;
        *sample.user_header_mut() = ActionChunk {
            version: WIRE_VERSION,
            flags: 0,
            seq,
            episode: meta.episode,
            chunk: meta.chunk,
            rows: self.rows as u32,
            action_dim: self.action_dim as u32,
            n_exec: meta.n_exec,
            routes: meta.routes,
            t_obs_ns: meta.t_obs_ns,
            t_ready_ns: meta.t_ready_ns,
        };
        sample
            .write_from_slice(actions)
            .send()
            .map_err(|e| ipc_error("publish a chunk", &self.service, e))?;
        self.seq += 1;
        Ok(seq)
    }
}

type ChunkSample = iceoryx2::sample::Sample<ipc::Service, [f32], ActionChunk>;

/// Receives published chunks.
pub struct ChunkSubscriber {
    /// A chunk taken off the queue but not yet handed out (the caller's buffer was too
    /// small); the next `receive` returns it first.
    held: Option<ChunkSample>,
    subscriber: Subscriber<ipc::Service, [f32], ActionChunk>,
    service: String,
    _node: Node<ipc::Service>,
}

impl ChunkSubscriber {
    /// Opens (or creates, so it may start before the publisher) the action-chunk service.
    pub fn open(service: &str) -> Result<Self, ShmError> {
        let node = super::create_node("failpatch-chunk-subscriber")?;
        let subscriber = node
            .service_builder(&super::service_name(service)?)
            .publish_subscribe::<[f32]>()
            .user_header::<ActionChunk>()
            .open_or_create()
            .map_err(|e| ipc_error("open the action-chunk service", service, e))?
            .subscriber_builder()
            .create()
            .map_err(|e| ipc_error("create the chunk subscriber", service, e))?;
        Ok(ChunkSubscriber {
            held: None,
            subscriber,
            service: service.to_string(),
            _node: node,
        })
    }

    /// Waits up to `timeout` for the next chunk and copies its actions into `out`.
    ///
    /// Returns `Ok(None)` when none arrived in time (a chunk found after the timeout is
    /// kept for the next call, never returned late). `out` must hold at least `rows * action_dim`
    /// values; it is written only when a chunk is returned. A chunk that does not fit is
    /// kept (an `InvalidArgument` error) and returned by the next call.
    pub fn receive(
        &mut self,
        timeout: Duration,
        out: &mut [f32],
    ) -> Result<Option<ActionChunk>, ShmError> {
        let deadline = Instant::now() + timeout;
        let mut first_look = true;
        loop {
            let sample = match self.held.take() {
                Some(held) => Some(held),
                None => self
                    .subscriber
                    .receive()
                    .map_err(|e| ipc_error("receive a chunk", &self.service, e))?,
            };
            if let Some(sample) = sample {
                if !first_look && Instant::now() > deadline {
                    // Found after the timeout (this thread slept or was preempted past
                    // it): a miss, and the chunk stays for the next call, so nothing is
                    // lost. A chunk already queued when the call began is always taken.
                    self.held = Some(sample);
                    return Ok(None);
                }
                let header = *sample.user_header();
                let n = header.rows as usize * header.action_dim as usize;
                let payload: &[f32] = sample.payload();
                if payload.len() != n {
                    return Err(ShmError::BadResponse(format!(
                        "chunk header says {n} values, payload holds {}",
                        payload.len()
                    )));
                }
                if out.len() < n {
                    let message = format!("output holds {} values, the chunk has {n}", out.len());
                    self.held = Some(sample);
                    return Err(ShmError::InvalidArgument(message));
                }
                out[..n].copy_from_slice(payload);
                return Ok(Some(header));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            std::thread::sleep(POLL_INTERVAL.min(deadline - now));
            first_look = false;
        }
    }
}
