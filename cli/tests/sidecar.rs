//! The iceoryx2 sidecar across real processes (contract 3): `failpatch sidecar` is spawned
//! as a child, clients talk to it through shared memory, and processes are killed with
//! SIGKILL on purpose. Every test uses its own service names (pid + test name).

use failpatch::controller::{Controller, ControllerOptions, Lead, TickStatus};
use failpatch::policy::Policy;
use failpatch::reb::InitOptions;
use failpatch::shm::wire::{PatchRequest, PatchResponse, WIRE_VERSION};
use failpatch::shm::{ChunkSubscriber, ShmClient, ShmError};
use failpatch::{Patcher, Reb};
use failpatch_testkit::{write_test_policy, TestPolicyOptions};
use iceoryx2::prelude::*;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_failpatch");
/// Small REB shapes: the transport, not the kernels, is under test here.
const D: usize = 64;
const A: usize = 8;
const ROWS: usize = 50;

fn service(test: &str) -> String {
    format!("failpatch-test/{}/{test}", std::process::id())
}

fn write_reb(dir: &Path, null_bias: f32) -> PathBuf {
    let path = dir.join("reb.safetensors");
    InitOptions {
        hidden_dim: D,
        expert_dim: 32,
        num_experts: 4,
        action_dim: A,
        seed: 3,
        null_bias,
        ..InitOptions::default()
    }
    .write(&path)
    .unwrap();
    path
}

/// Deterministic hidden states; `scale` moves the router between routes.
fn hidden(rows: usize, seed: u32) -> Vec<f32> {
    (0..rows * D)
        .map(|i| {
            let x = (i as u32)
                .wrapping_mul(2_654_435_761)
                .wrapping_add(seed * 97)
                % 1000;
            (x as f32 / 500.0 - 1.0) * (1.0 + seed as f32 * 0.5)
        })
        .collect()
}

/// A sidecar child process that is killed when dropped.
struct SidecarProcess(Child);

impl SidecarProcess {
    fn start(reb: &Path, service: &str) -> Self {
        let child = Command::new(BIN)
            .args(["sidecar", "--reb"])
            .arg(reb)
            .args(["--service", service, "--max-rows", &ROWS.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        SidecarProcess(child)
    }

    fn signal(&self, signal: i32) {
        // SAFETY: kill(2) on our own child's pid.
        assert_eq!(unsafe { libc::kill(self.0.id() as i32, signal) }, 0);
    }

    fn wait(&mut self) -> std::process::ExitStatus {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            if let Some(status) = self.0.try_wait().unwrap() {
                return status;
            }
            assert!(Instant::now() < deadline, "the sidecar did not exit");
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for SidecarProcess {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Opens a client, retrying while the sidecar starts.
fn connect(service: &str) -> ShmClient {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        match ShmClient::open(service, ROWS, D) {
            Ok(c) => return c,
            Err(ShmError::Unavailable(_)) if Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(20))
            }
            Err(e) => panic!("could not connect to {service}: {e}"),
        }
    }
}

/// Patches until the sidecar answers (it may still be creating its server port).
fn patch_until_served(client: &mut ShmClient, z: &[f32], rows: usize) -> (Vec<f32>, u32) {
    let mut v = vec![0.0; rows * A];
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        match client.patch(z, rows, Duration::from_millis(500), &mut v, None) {
            Ok(info) => return (v, info.route),
            Err(ShmError::Timeout(_)) if Instant::now() < deadline => {}
            Err(e) => panic!("patch failed: {e}"),
        }
    }
}

fn assert_close(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= 1e-5 * w.abs().max(1.0),
            "{what}[{i}]: {g} vs {w}"
        );
    }
}

#[test]
fn answers_equal_the_in_process_patch_and_malformed_requests_get_statuses() {
    let dir = tempfile::tempdir().unwrap();
    let reb_path = write_reb(dir.path(), 0.0);
    let name = service("values");
    let _sidecar = SidecarProcess::start(&reb_path, &name);
    let mut client = connect(&name);
    let mut reference = Patcher::new(Arc::new(Reb::load(&reb_path).unwrap()), ROWS).unwrap();

    let mut routes = Vec::new();
    for (rows, seed) in [(50, 0), (17, 1), (1, 2), (50, 3), (50, 6)] {
        let z = hidden(rows, seed);
        patch_until_served(&mut client, &z, rows);
        let mut want_v = vec![0.0; rows * A];
        let mut want_z = vec![0.0; rows * D];
        let want = reference
            .patch(&z, rows, D, Some(&mut want_v), Some(&mut want_z))
            .unwrap();
        let mut v = vec![f32::NAN; rows * A];
        let mut zp = vec![f32::NAN; rows * D];
        let got = client
            .patch(&z, rows, Duration::from_secs(5), &mut v, Some(&mut zp))
            .unwrap();
        assert_eq!(got.route, want.route);
        assert_eq!(got.num_routes, 5);
        assert_eq!(got.action_dim, A);
        assert_close(&got.probs, &want.probs, "probs");
        assert_close(&v, &want_v, "v");
        assert_close(&zp, &want_z, "Z'");
        assert!(got.compute_ns > 0);
        routes.push(got.route);
    }
    assert!(
        routes.iter().any(|&r| r != routes[0]),
        "the cases should take more than one route: {routes:?}"
    );

    // A client with the wrong width: the sidecar answers with a shape error, the outputs
    // stay untouched, and it keeps serving.
    let mut wide = ShmClient::open(&name, ROWS, D + 1).unwrap();
    let mut v = vec![f32::NAN; ROWS * A];
    let err = wide
        .patch(
            &vec![0.5; ROWS * (D + 1)],
            ROWS,
            Duration::from_secs(5),
            &mut v,
            None,
        )
        .unwrap_err();
    assert!(matches!(err, ShmError::Rejected(5)), "{err}");
    assert!(
        v.iter().all(|x| x.is_nan()),
        "outputs untouched on an error"
    );
    let mut z = hidden(ROWS, 0);
    z[77] = f32::NAN;
    let err = client
        .patch(&z, ROWS, Duration::from_secs(5), &mut v, None)
        .unwrap_err();
    assert!(matches!(err, ShmError::Rejected(6)), "NaN: {err}");
    z[77] = f32::INFINITY;
    assert!(matches!(
        client.patch(&z, ROWS, Duration::from_secs(5), &mut v, None),
        Err(ShmError::Rejected(6))
    ));

    // Headers no well-behaved client sends, through a raw iceoryx2 client.
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    let raw = node
        .service_builder(&ServiceName::new(&name).unwrap())
        .request_response::<[f32], [f32]>()
        .request_user_header::<PatchRequest>()
        .response_user_header::<PatchResponse>()
        .open()
        .unwrap()
        .client_builder()
        .initial_max_slice_len(ROWS * D + 100)
        .create()
        .unwrap();
    let good = PatchRequest {
        version: WIRE_VERSION,
        seq: 1000,
        rows: ROWS as u32,
        dim: D as u32,
        ..PatchRequest::default()
    };
    let cases: [(PatchRequest, usize, i32); 7] = [
        (PatchRequest { version: 2, ..good }, ROWS * D, 4),
        (PatchRequest { version: 0, ..good }, ROWS * D, 4),
        (PatchRequest { flags: 6, ..good }, ROWS * D, 4),
        (PatchRequest { rows: 0, ..good }, 0, 2),
        (PatchRequest { rows: 51, ..good }, 51 * D, 2),
        (good, ROWS * D - 1, 5),
        (PatchRequest { rows: 10, ..good }, ROWS * D, 5),
    ];
    for (i, (header, len, status)) in cases.into_iter().enumerate() {
        let header = PatchRequest {
            seq: 1000 + i as u64,
            ..header
        };
        let mut request = raw.loan_slice_uninit(len).unwrap();
        *request.user_header_mut() = header;
        let pending = request.write_from_fn(|j| j as f32 * 1e-3).send().unwrap();
        // No request-ready notification: the sidecar's periodic wake-up must find it too.
        let deadline = Instant::now() + Duration::from_secs(5);
        let response = loop {
            if let Some(r) = pending.receive().unwrap() {
                break r;
            }
            assert!(Instant::now() < deadline, "case {i}: no response");
            std::thread::sleep(Duration::from_millis(1));
        };
        let h = *response.user_header();
        assert_eq!(h.status, status, "case {i}: {header:?}");
        assert_eq!(h.seq, header.seq, "case {i}: seq echoed");
        assert_eq!(response.payload().len(), 0, "case {i}: empty payload");
    }
    // Still serving.
    let z = hidden(ROWS, 0);
    let mut v = vec![0.0; ROWS * A];
    client
        .patch(&z, ROWS, Duration::from_secs(5), &mut v, None)
        .unwrap();
}

#[test]
fn no_sidecar_is_unavailable_and_bad_arguments_are_refused() {
    assert!(matches!(
        ShmClient::open(&service("nobody"), ROWS, D),
        Err(ShmError::Unavailable(_))
    ));
    assert!(matches!(
        ShmClient::open("", ROWS, D),
        Err(ShmError::InvalidServiceName { .. })
    ));
    assert!(matches!(
        ShmClient::open(&service("zero"), 0, D),
        Err(ShmError::InvalidArgument(_))
    ));
}

#[test]
fn absurd_max_rows_is_refused_at_start_not_served_forever() {
    let dir = tempfile::tempdir().unwrap();
    let reb = write_reb(dir.path(), 0.0);
    for rows in ["9223372036854775808", "1099511627776", "70000"] {
        let out = Command::new(BIN)
            .args(["sidecar", "--reb"])
            .arg(&reb)
            .args(["--service", &service("rows"), "--max-rows", rows])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "--max-rows {rows}: {stderr}");
        assert!(stderr.contains("max_rows"), "--max-rows {rows}: {stderr}");
    }
}

#[test]
fn a_killed_sidecar_times_out_and_a_restarted_one_serves_the_same_client() {
    let dir = tempfile::tempdir().unwrap();
    let reb_path = write_reb(dir.path(), 0.0);
    let name = service("restart");
    let mut sidecar = SidecarProcess::start(&reb_path, &name);
    let mut client = connect(&name);
    let z = hidden(ROWS, 1);
    let (served_v, _) = patch_until_served(&mut client, &z, ROWS);

    // arm() wakes the sidecar ahead of a request; an arm that no request follows leaves it
    // serving as before.
    client.arm().unwrap();
    assert_eq!(patch_until_served(&mut client, &z, ROWS).0, served_v);
    client.arm().unwrap();
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(patch_until_served(&mut client, &z, ROWS).0, served_v);

    // Zero-copy on the caller's side: Z written straight into the loaned request.
    let slot = client.loan(ROWS).unwrap();
    assert_eq!(slot.len(), ROWS * D);
    for (s, x) in slot.iter_mut().zip(&z) {
        s.write(*x);
    }
    let mut loaned_v = vec![0.0; ROWS * A];
    // SAFETY: every value of the loan was written just above.
    unsafe { client.send_loaned(Duration::from_secs(30), &mut loaned_v, None) }.unwrap();
    assert_eq!(
        loaned_v, served_v,
        "a loaned request is answered as a copied one"
    );
    // SAFETY: nothing is loaned, so nothing is read.
    let again = unsafe { client.send_loaned(Duration::from_secs(1), &mut loaned_v, None) };
    assert!(
        matches!(again, Err(ShmError::InvalidArgument(_))),
        "{again:?}"
    );
    assert!(matches!(
        client.loan(ROWS + 1),
        Err(ShmError::InvalidArgument(_))
    ));

    // A stopped sidecar (SIGSTOP): short deadlines time out, outputs untouched, more
    // requests than iceoryx2 buffers per client; resumed, it skips the abandoned ones and
    // serves the next request.
    sidecar.signal(libc::SIGSTOP);
    let mut v = vec![f32::NAN; ROWS * A];
    for _ in 0..12 {
        let err = client
            .patch(&z, ROWS, Duration::from_micros(500), &mut v, None)
            .unwrap_err();
        assert!(matches!(err, ShmError::Timeout(_)), "{err}");
        assert!(v.iter().all(|x| x.is_nan()), "outputs untouched on a miss");
    }
    sidecar.signal(libc::SIGCONT);
    assert_eq!(patch_until_served(&mut client, &z, ROWS).0, served_v);

    sidecar.0.kill().unwrap();
    sidecar.wait();
    let mut v = vec![f32::NAN; ROWS * A];
    for _ in 0..6 {
        // More misses than iceoryx2's active requests per client: none may block.
        let started = Instant::now();
        let err = client
            .patch(&z, ROWS, Duration::from_millis(200), &mut v, None)
            .unwrap_err();
        let took = started.elapsed();
        assert!(matches!(err, ShmError::Timeout(_)), "{err}");
        assert!(
            took < Duration::from_secs(2),
            "a missed deadline took {took:?}"
        );
        assert!(v.iter().all(|x| x.is_nan()), "outputs untouched on a miss");
    }

    let mut restarted = SidecarProcess::start(&reb_path, &name);
    let (v, _) = patch_until_served(&mut client, &z, ROWS);
    assert_eq!(
        v, served_v,
        "the restarted sidecar answers as the first did"
    );

    // Killed again with no client attached: the stale service belongs to dead nodes only,
    // and the next sidecar must still start and serve a new client.
    drop(client);
    restarted.0.kill().unwrap();
    restarted.wait();
    let mut third = SidecarProcess::start(&reb_path, &name);
    let mut client = connect(&name);
    let (v, _) = patch_until_served(&mut client, &z, ROWS);
    assert_eq!(v, served_v);
    assert!(
        third.0.try_wait().unwrap().is_none(),
        "the third sidecar is running"
    );
}

#[test]
fn sigint_and_sigterm_shut_down_cleanly_even_right_after_start() {
    let dir = tempfile::tempdir().unwrap();
    let reb_path = write_reb(dir.path(), 0.0);
    for (signal, tag) in [(libc::SIGINT, "sigint"), (libc::SIGTERM, "sigterm")] {
        let name = service(tag);
        let mut sidecar = SidecarProcess::start(&reb_path, &name);
        drop(connect(&name)); // the service exists: the sidecar is up
        sidecar.signal(signal);
        let status = sidecar.wait();
        assert!(status.success(), "{tag}: {status:?}");
        let mut log = String::new();
        std::io::Read::read_to_string(sidecar.0.stderr.as_mut().unwrap(), &mut log).unwrap();
        assert!(log.contains("sidecar ready"), "{log}");
        assert!(log.contains("sidecar stopped"), "{log}");
    }
}

#[test]
fn a_termination_request_followed_by_sigcont_is_not_lost() {
    // systemd stops a service with SIGTERM then SIGCONT; iceoryx2 0.10's signal slot lost
    // the SIGTERM about one time in ten. Ten tries, both termination signals.
    let dir = tempfile::tempdir().unwrap();
    let reb_path = write_reb(dir.path(), 0.0);
    for attempt in 0..10 {
        let signal = if attempt % 2 == 0 {
            libc::SIGTERM
        } else {
            libc::SIGINT
        };
        let name = service(&format!("sigcont{attempt}"));
        let mut sidecar = SidecarProcess::start(&reb_path, &name);
        let mut client = connect(&name);
        // Armed, the sidecar is polling (where the lost request was seen).
        client.arm().unwrap();
        sidecar.signal(signal);
        sidecar.signal(libc::SIGCONT);
        let status = sidecar.wait();
        assert!(
            status.success(),
            "attempt {attempt} (signal {signal}): {status:?}"
        );
    }
}

/// Run as a child process by the test below: patches in a loop and prints each answer.
#[test]
#[ignore = "a helper process of a_killed_client_costs_the_sidecar_nothing"]
fn client_process() {
    let Ok(name) = std::env::var("FAILPATCH_TEST_CLIENT_SERVICE") else {
        return;
    };
    let mut client = connect(&name);
    let z = hidden(ROWS, 2);
    let mut v = vec![0.0; ROWS * A];
    for i in 0.. {
        if client
            .patch(&z, ROWS, Duration::from_secs(1), &mut v, None)
            .is_ok()
        {
            println!("served {i}");
        }
    }
}

#[test]
fn a_killed_client_costs_the_sidecar_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let reb_path = write_reb(dir.path(), 0.0);
    let name = service("client-kill");
    let _sidecar = SidecarProcess::start(&reb_path, &name);
    drop(connect(&name));
    // Kill more clients mid-loop than the service has client slots (iceoryx2's default is
    // 8 per service): their leftovers must be reclaimed, not accumulate.
    for round in 0..10 {
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "client_process", "--ignored", "--nocapture"])
            .env("FAILPATCH_TEST_CLIENT_SERVICE", &name)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let mut served = 0;
        while served < 3 {
            let line = lines.next().expect("client process ended").unwrap();
            if line.starts_with("served") {
                served += 1;
            }
        }
        child.kill().unwrap(); // SIGKILL, most likely with a request in flight
        child.wait().unwrap();
        let mut client = connect(&name);
        let z = hidden(ROWS, round);
        patch_until_served(&mut client, &z, ROWS);
    }
}

#[test]
fn the_controller_publishes_every_chunk_it_produces() {
    let dir = tempfile::tempdir().unwrap();
    write_test_policy(dir.path(), &TestPolicyOptions::small()).unwrap();
    let policy = Policy::load(dir.path(), failpatch::backend::BackendKind::Tract).unwrap();
    let m = policy.manifest().clone();
    let name = service("chunks");
    let mut subscriber = ChunkSubscriber::open(&name).unwrap();
    let options = ControllerOptions {
        n_exec: 4,
        lead: Lead::Ticks(2),
        blend: false,
        seed: 5,
        ..ControllerOptions::default()
    };
    let mut controller =
        Controller::with_chunk_service(policy, None, options, Some(&name)).unwrap();
    let dims = controller.action_dim();
    controller.push_observation(|_| {}).unwrap();

    // A buffer that is too small: an error, and the chunk is kept for the next call.
    let mut small = [f32::NAN; 1];
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        match subscriber.receive(Duration::from_millis(10), &mut small) {
            Ok(None) => assert!(Instant::now() < deadline, "no chunk published"),
            Err(ShmError::InvalidArgument(_)) => break,
            other => panic!("expected a too-small-buffer error, got {other:?}"),
        }
    }
    assert!(small[0].is_nan(), "nothing written on the error");
    let mut chunk = vec![f32::NAN; m.horizon * dims];
    let header = subscriber
        .receive(Duration::from_secs(30), &mut chunk)
        .unwrap()
        .expect("no chunk published");
    assert_eq!(header.version, WIRE_VERSION);
    assert_eq!(header.seq, 0);
    assert_eq!(header.chunk, 0);
    assert_eq!(header.rows as usize, m.horizon);
    assert_eq!(header.action_dim as usize, dims);
    assert_eq!(header.n_exec, 4);
    assert!(
        header.routes[..m.num_steps].iter().all(|&r| r == 0),
        "no REB: Null route"
    );
    assert!(header.routes[m.num_steps..].iter().all(|&r| r == 255));
    assert!(header.t_obs_ns > 0 && header.t_ready_ns >= header.t_obs_ns);

    // The ticks execute exactly the published chunk's first rows.
    let mut action = vec![0.0; dims];
    let started = Instant::now();
    while controller.tick(&mut action) == TickStatus::NotReady {
        assert!(started.elapsed() < Duration::from_secs(30));
        std::thread::sleep(Duration::from_millis(1));
    }
    assert_eq!(action, chunk[..dims]);
    for row in 1..4 {
        assert_eq!(controller.tick(&mut action), TickStatus::Ok);
        assert_eq!(action, chunk[row * dims..(row + 1) * dims], "row {row}");
    }
    // The next chunk follows with the next seq.
    controller.push_observation(|_| {}).unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let next = loop {
        controller.tick(&mut action);
        if let Some(h) = subscriber
            .receive(Duration::from_millis(5), &mut chunk)
            .unwrap()
        {
            break h;
        }
        assert!(Instant::now() < deadline, "second chunk never published");
    };
    assert_eq!((next.seq, next.chunk), (1, 1));
}

/// A REB like `write_reb`'s with another seed: another patch for the same input.
fn write_other_reb(dir: &Path) -> PathBuf {
    let path = dir.join("other.safetensors");
    InitOptions {
        hidden_dim: D,
        expert_dim: 32,
        num_experts: 4,
        action_dim: A,
        seed: 9,
        null_bias: -4.0,
        ..InitOptions::default()
    }
    .write(&path)
    .unwrap();
    path
}

/// Starts a second sidecar on `name` and returns its exit status and stderr.
fn second_sidecar(reb: &Path, name: &str) -> (std::process::ExitStatus, String) {
    let mut second = SidecarProcess::start(reb, name);
    let status = second.wait();
    let mut stderr = String::new();
    std::io::Read::read_to_string(second.0.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    (status, stderr)
}

#[test]
fn a_second_sidecar_on_a_served_service_exits_1_naming_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let (reb, other) = (write_reb(dir.path(), -4.0), write_other_reb(dir.path()));
    let name = service("second");
    let first = SidecarProcess::start(&reb, &name);
    let mut client = connect(&name);
    let z = hidden(ROWS, 2);
    let (want, _) = patch_until_served(&mut client, &z, ROWS);
    let (status, stderr) = second_sidecar(&other, &name);
    assert_eq!(
        status.code(),
        Some(1),
        "the second sidecar must not serve: {stderr}"
    );
    let line = stderr.trim_end();
    assert!(!line.contains('\n'), "one line: {stderr:?}");
    assert!(
        line.contains("already served") && line.contains(&first.0.id().to_string()),
        "the error names the running sidecar (pid {}): {line}",
        first.0.id()
    );
    // Every answer still comes from the first sidecar's REB.
    for _ in 0..100 {
        assert_eq!(patch_until_served(&mut client, &z, ROWS).0, want);
    }
}

#[test]
fn under_cpu_load_with_a_kill_and_a_second_sidecar_no_ok_is_late_or_from_another_reb() {
    let dir = tempfile::tempdir().unwrap();
    let (reb, other) = (write_reb(dir.path(), -4.0), write_other_reb(dir.path()));
    let name = service("stress");
    let z = hidden(ROWS, 3);
    let want = {
        let reb = Arc::new(Reb::load(&reb).unwrap());
        let mut local = Patcher::new(reb, ROWS).unwrap();
        let mut v = vec![0.0; ROWS * A];
        local.patch(&z, ROWS, D, Some(&mut v), None).unwrap();
        v
    };
    let mut sidecar = SidecarProcess::start(&reb, &name);
    let mut client = connect(&name);
    patch_until_served(&mut client, &z, ROWS);

    // Two busy threads on this 2-core machine's cores: the client and the sidecar are
    // preempted at random points, as on a loaded robot computer.
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let load: Vec<_> = (0..2)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut x = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            })
        })
        .collect();
    // The return after the library's last look at the clock; a preemption in it is
    // allowed for 1 % of the answers.
    let slack = Duration::from_micros(500);
    let (mut calls, mut ok, mut late) = (0u32, 0u32, Vec::new());
    let mut round = |client: &mut ShmClient, n: u32| {
        for i in 0..n {
            let budget = Duration::from_micros([300, 1000, 3000][i as usize % 3]);
            let mut v = vec![f32::NAN; ROWS * A];
            let started = Instant::now();
            let result = client.patch(&z, ROWS, budget, &mut v, None);
            let took = started.elapsed();
            calls += 1;
            match result {
                Ok(_) => {
                    ok += 1;
                    assert_eq!(v, want, "an answer from another REB");
                    if took > budget + slack {
                        late.push((budget, took));
                    }
                }
                Err(ShmError::Timeout(_)) => {
                    assert!(v.iter().all(|x| x.is_nan()), "outputs written on a miss")
                }
                Err(e) => panic!("{e}"),
            }
        }
    };
    round(&mut client, 600);
    let (status, stderr) = second_sidecar(&other, &name);
    assert_eq!(status.code(), Some(1), "{stderr}");
    round(&mut client, 600);
    sidecar.0.kill().unwrap();
    sidecar.wait();
    round(&mut client, 50);
    let _restarted = SidecarProcess::start(&reb, &name);
    // Served again (the deadline-free wait), then more rounds against the new process.
    let deadline = Instant::now() + Duration::from_secs(30);
    while client
        .patch(
            &z,
            ROWS,
            Duration::from_millis(200),
            &mut vec![0.0; ROWS * A],
            None,
        )
        .is_err()
    {
        assert!(
            Instant::now() < deadline,
            "the restarted sidecar never served"
        );
    }
    round(&mut client, 600);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for t in load {
        t.join().unwrap();
    }
    assert!(ok > 0, "no request was served under load ({calls} calls)");
    assert!(
        late.len() as u32 <= calls / 100,
        "{} of {ok} OK answers came back after their deadline + {slack:?}: {:?}",
        late.len(),
        &late[..late.len().min(10)]
    );
    eprintln!("stress: {calls} calls, {ok} OK, {} late", late.len());
}
