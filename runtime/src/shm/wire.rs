//! Contract 3's wire format: the `#[repr(C)]` headers of the patch and action-chunk
//! services, and the validation a request passes before the sidecar touches its payload.
//!
//! The headers carry fixed iceoryx2 type names (`failpatch::PatchRequest`, ...), so a
//! client in another language connects by declaring a struct with the same fields in the
//! same order and the same type name (Python: a `ctypes.Structure` with a `type_name()`
//! classmethod). Payloads are `[f32]`, row-major. Never reorder or resize a field: bump
//! [`WIRE_VERSION`] instead.

use iceoryx2::prelude::ZeroCopySend;

use crate::reb::MAX_ROUTES;

/// The only wire version this build speaks (`version` of every header).
pub const WIRE_VERSION: u32 = 1;

/// Request flag, bit 0: also return the patched hidden states Z' after v.
pub const FLAG_RETURN_HIDDEN: u32 = 1;

/// Default name of the patch (request-response) service.
pub const DEFAULT_PATCH_SERVICE: &str = "failpatch/patch";

/// Default name of the action-chunk (publish-subscribe) service.
pub const DEFAULT_ACTIONS_SERVICE: &str = "failpatch/actions";

/// Suffix of the event service a client notifies after sending a request.
pub const REQUEST_READY_SUFFIX: &str = "/request-ready";

/// Suffix of the event service the sidecar notifies after each answer.
pub const RESPONSE_READY_SUFFIX: &str = "/response-ready";

/// Header of one patch request; the payload is Z (`rows * dim` f32, row-major).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("failpatch::PatchRequest")]
pub struct PatchRequest {
    /// Wire version, [`WIRE_VERSION`].
    pub version: u32,
    /// Bit 0 ([`FLAG_RETURN_HIDDEN`]): also return Z'. Other bits must be 0.
    pub flags: u32,
    /// Caller's sequence number, echoed in the response.
    pub seq: u64,
    /// Episode id (for the caller's logs; not interpreted).
    pub episode: u64,
    /// Chunk index within the episode (not interpreted).
    pub chunk: u32,
    /// Denoising step within the chunk (not interpreted).
    pub step: u32,
    /// Rows of Z (the chunk length H).
    pub rows: u32,
    /// Width of Z (the REB's hidden_dim d).
    pub dim: u32,
}

/// Header of one patch response; the payload is v (`rows * action_dim`), then Z'
/// (`rows * dim`) when `flags` bit 0 is set. On an error the payload is empty.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("failpatch::PatchResponse")]
pub struct PatchResponse {
    /// Wire version, [`WIRE_VERSION`].
    pub version: u32,
    /// 0 = ok, else the C ABI's `fp_status` code of the failure.
    pub status: i32,
    /// The request's `seq`.
    pub seq: u64,
    /// Route applied: 0 = Null, r >= 1 = expert r.
    pub route: u32,
    /// Valid entries of `probs` (K + 1).
    pub num_routes: u32,
    /// Router probabilities p_0..p_K; the rest are 0.
    pub probs: [f32; MAX_ROUTES],
    /// Rows answered.
    pub rows: u32,
    /// Width of each row of v (A; 0 when the REB carries no action_proj).
    pub action_dim: u32,
    /// Bit 0: Z' follows v.
    pub flags: u32,
    /// Time the sidecar spent validating and patching, in nanoseconds.
    pub compute_ns: u32,
}

/// Header of one published action chunk; the payload is `rows * action_dim` f32.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("failpatch::ActionChunk")]
pub struct ActionChunk {
    /// Wire version, [`WIRE_VERSION`].
    pub version: u32,
    /// Reserved, 0.
    pub flags: u32,
    /// Publisher's sequence number (one per chunk, from 0).
    pub seq: u64,
    /// Episode id.
    pub episode: u64,
    /// Chunk index within the episode.
    pub chunk: u32,
    /// Rows (H).
    pub rows: u32,
    /// Robot action dims per row.
    pub action_dim: u32,
    /// Rows the controller executes before replanning.
    pub n_exec: u32,
    /// Route per denoising step (first N valid; 255 past N).
    pub routes: [u8; 16],
    /// CLOCK_MONOTONIC ns when the observation was taken.
    pub t_obs_ns: u64,
    /// CLOCK_MONOTONIC ns when the chunk was ready.
    pub t_ready_ns: u64,
}

/// Why a request was refused before patching. Each maps to an `fp_status` code.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum RequestError {
    /// `version` is not [`WIRE_VERSION`].
    #[error("unknown wire version {0} (this sidecar speaks {WIRE_VERSION})")]
    UnknownVersion(u32),
    /// `flags` has bits this version does not define.
    #[error("unknown request flags {0:#x} (only bit 0, return Z', is defined)")]
    UnknownFlags(u32),
    /// `rows` is 0 or above the sidecar's `max_rows`.
    #[error("rows = {rows} is outside 1..={max_rows}")]
    Rows {
        /// Rows in the header.
        rows: u32,
        /// The sidecar's limit.
        max_rows: usize,
    },
    /// `dim` is not the REB's hidden width.
    #[error("dim = {dim} does not match the REB's hidden_dim {expected}")]
    Dim {
        /// Width in the header.
        dim: u32,
        /// The REB's d.
        expected: usize,
    },
    /// The payload does not hold `rows * dim` values.
    #[error("payload holds {found} f32 values, header says rows * dim = {expected}")]
    PayloadLength {
        /// `rows * dim`.
        expected: usize,
        /// Payload length in elements.
        found: usize,
    },
}

impl RequestError {
    /// The `fp_status` code this error is answered with.
    pub fn status(&self) -> i32 {
        match self {
            RequestError::UnknownVersion(_) | RequestError::UnknownFlags(_) => {
                crate::status::fp_status::FP_STATUS_INVALID_FORMAT as i32
            }
            RequestError::Rows { .. } => {
                crate::status::fp_status::FP_STATUS_INVALID_ARGUMENT as i32
            }
            RequestError::Dim { .. } | RequestError::PayloadLength { .. } => {
                crate::status::fp_status::FP_STATUS_SHAPE_MISMATCH as i32
            }
        }
    }
}

/// A request that passed [`validate_request`]: sizes agree with each other and the REB.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ValidRequest {
    /// Rows of Z.
    pub rows: usize,
    /// Whether Z' is to follow v.
    pub return_hidden: bool,
}

/// Checks a request header against its payload length (elements) and the server's
/// limits. Values (NaN/Inf) are checked by the patch itself, on the same pass that pools.
pub fn validate_request(
    header: &PatchRequest,
    payload_len: usize,
    hidden_dim: usize,
    max_rows: usize,
) -> Result<ValidRequest, RequestError> {
    if header.version != WIRE_VERSION {
        return Err(RequestError::UnknownVersion(header.version));
    }
    if header.flags & !FLAG_RETURN_HIDDEN != 0 {
        return Err(RequestError::UnknownFlags(header.flags));
    }
    let rows = header.rows as usize;
    if rows == 0 || rows > max_rows {
        return Err(RequestError::Rows {
            rows: header.rows,
            max_rows,
        });
    }
    if header.dim as usize != hidden_dim {
        return Err(RequestError::Dim {
            dim: header.dim,
            expected: hidden_dim,
        });
    }
    let expected = rows * hidden_dim;
    if payload_len != expected {
        return Err(RequestError::PayloadLength {
            expected,
            found: payload_len,
        });
    }
    Ok(ValidRequest {
        rows,
        return_hidden: header.flags & FLAG_RETURN_HIDDEN != 0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn good() -> PatchRequest {
        PatchRequest {
            version: 1,
            flags: 0,
            seq: 7,
            episode: 0,
            chunk: 0,
            step: 0,
            rows: 50,
            dim: 1024,
        }
    }

    #[test]
    fn header_layouts_are_the_contracts() {
        // Python/C clients declare these layouts field by field; a change here breaks them.
        assert_eq!(std::mem::size_of::<PatchRequest>(), 40);
        assert_eq!(std::mem::size_of::<PatchResponse>(), 104);
        assert_eq!(std::mem::size_of::<ActionChunk>(), 72);
        assert_eq!(std::mem::offset_of!(PatchResponse, probs), 24);
        assert_eq!(std::mem::offset_of!(PatchResponse, compute_ns), 100);
        assert_eq!(std::mem::offset_of!(ActionChunk, routes), 40);
        assert_eq!(std::mem::offset_of!(ActionChunk, t_ready_ns), 64);
        unsafe {
            use iceoryx2::prelude::ZeroCopySend as _;
            assert_eq!(PatchRequest::type_name(), "failpatch::PatchRequest");
            assert_eq!(PatchResponse::type_name(), "failpatch::PatchResponse");
            assert_eq!(ActionChunk::type_name(), "failpatch::ActionChunk");
        }
    }

    #[test]
    fn each_defect_is_named() {
        assert_eq!(
            validate_request(&good(), 51200, 1024, 50),
            Ok(ValidRequest {
                rows: 50,
                return_hidden: false
            })
        );
        let r = PatchRequest { flags: 1, ..good() };
        assert!(validate_request(&r, 51200, 1024, 50).unwrap().return_hidden);
        let r = PatchRequest {
            version: 2,
            ..good()
        };
        assert_eq!(
            validate_request(&r, 51200, 1024, 50),
            Err(RequestError::UnknownVersion(2))
        );
        let r = PatchRequest { flags: 2, ..good() };
        assert_eq!(
            validate_request(&r, 51200, 1024, 50),
            Err(RequestError::UnknownFlags(2))
        );
        let r = PatchRequest { rows: 0, ..good() };
        assert_eq!(
            validate_request(&r, 0, 1024, 50),
            Err(RequestError::Rows {
                rows: 0,
                max_rows: 50
            })
        );
        let r = PatchRequest { rows: 51, ..good() };
        assert!(matches!(
            validate_request(&r, 51 * 1024, 1024, 50),
            Err(RequestError::Rows { .. })
        ));
        let r = PatchRequest {
            dim: 1023,
            ..good()
        };
        assert_eq!(
            validate_request(&r, 50 * 1023, 1024, 50),
            Err(RequestError::Dim {
                dim: 1023,
                expected: 1024
            })
        );
        assert_eq!(
            validate_request(&good(), 51199, 1024, 50),
            Err(RequestError::PayloadLength {
                expected: 51200,
                found: 51199
            })
        );
    }

    proptest! {
        /// Random headers and payload sizes: validation never panics, and whatever it
        /// accepts is exactly consistent with the REB and the payload.
        #[test]
        fn random_headers_are_accepted_only_when_consistent(
            version in prop_oneof![Just(1u32), any::<u32>()],
            flags in prop_oneof![Just(0u32), Just(1u32), any::<u32>()],
            rows in prop_oneof![0u32..=60, any::<u32>()],
            dim in prop_oneof![Just(64u32), any::<u32>()],
            payload_len in prop_oneof![0usize..=4000, any::<usize>()],
            max_rows in 1usize..=60,
        ) {
            let h = PatchRequest { version, flags, rows, dim, ..PatchRequest::default() };
            if let Ok(v) = validate_request(&h, payload_len, 64, max_rows) {
                prop_assert_eq!(version, WIRE_VERSION);
                prop_assert!(flags <= 1);
                prop_assert!(v.rows >= 1 && v.rows <= max_rows);
                prop_assert_eq!(dim, 64);
                prop_assert_eq!(payload_len, v.rows * 64);
            } else {
                prop_assert!(version != 1 || flags > 1 || rows == 0 || rows as usize > max_rows
                    || dim != 64 || payload_len != rows as usize * 64);
            }
        }
    }
}
