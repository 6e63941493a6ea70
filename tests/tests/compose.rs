//! docker/compose.yaml for real, whenever a Docker engine is there (it says
//! so and passes when there is none): images from `scripts/docker-images.sh`
//! (a debootstrap base, the binaries this test run built), then one stack
//! under a project name of its own:
//! - embed-server becomes healthy through its healthcheck, serving a hub id
//!   from the `hf-cache` volume with HF_HUB_OFFLINE=1, its API key set
//!   through the environment and enforced;
//! - its vectors equal the host binary's within 1e-6;
//! - `compose stop` drains the requests in flight (all 200), and a restart
//!   serves from the cache volume again;
//! - `trainer encode` in a container across two replicas, one of them
//!   `docker kill`ed midway, completes and stores what an uninterrupted run
//!   stores;
//! - `compose down -v` leaves no container, volume or network behind.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use promptlam_tests::{
    ChildGuard, Server, bin_path, collect_dataset, max_abs_diff, png_b64, put_in_hub_cache, run_ok,
    stored_embeddings, tiny_models, workspace_root,
};
use serde_json::{Value, json};

const REPO_ID: &str = "promptlam/tiny-dinov2";
const COMMIT: &str = "89abcdef0123456789abcdef0123456789abcdef";
const API_KEY: &str = "compose-s3cret";

fn docker_engine() -> Result<(), String> {
    match Command::new("docker")
        .args(["info", "--format", "{{.ServerVersion}}"])
        .output()
    {
        Ok(out) if out.status.success() => Ok(()),
        Ok(out) => Err(String::from_utf8_lossy(&out.stderr).trim().to_string()),
        Err(e) => Err(format!("no docker command ({e})")),
    }
}

/// `docker compose` (v2) where installed, else `docker-compose` (v1).
fn compose_program() -> Vec<String> {
    let v2 = Command::new("docker")
        .args(["compose", "version"])
        .output()
        .is_ok_and(|o| o.status.success());
    if v2 {
        vec!["docker".into(), "compose".into()]
    } else {
        vec!["docker-compose".into()]
    }
}

/// One compose project: its name, files and environment; `down -v` when
/// dropped, so a failing test leaves nothing running either.
struct Stack {
    program: Vec<String>,
    project: String,
    env: Vec<(String, String)>,
}

impl Stack {
    fn cmd(&self, args: &[&str]) -> Command {
        let mut cmd = Command::new(&self.program[0]);
        cmd.args(&self.program[1..])
            .args(["--ansi", "never"])
            .arg("-p")
            .arg(&self.project)
            .arg("-f")
            .arg(workspace_root().join("docker/compose.yaml"))
            .args(["--profile", "replicas"])
            .args(args)
            // Unset unless `env` names it: compose passes it through.
            .env_remove("EMBED_SERVER_API_KEY")
            .envs(self.env.iter().map(|(k, v)| (k.as_str(), v.as_str())));
        cmd
    }

    fn run(&self, args: &[&str]) -> String {
        run_ok(&mut self.cmd(args))
    }

    /// The container ids of `service`, in replica order.
    fn containers(&self, service: &str) -> Vec<String> {
        let mut ids: Vec<(String, String)> = self
            .run(&["ps", "-q", service])
            .lines()
            .filter(|l| !l.is_empty())
            .map(|id| (inspect(id, "{{.Name}}"), id.to_string()))
            .collect();
        ids.sort();
        ids.into_iter().map(|(_, id)| id).collect()
    }

    /// Waits until every container of `service` is healthy.
    fn wait_healthy(&self, service: &str, replicas: usize) -> Duration {
        let started = Instant::now();
        loop {
            let ids = self.containers(service);
            let states: Vec<String> = ids
                .iter()
                .map(|id| inspect(id, "{{.State.Health.Status}}"))
                .collect();
            if ids.len() == replicas && states.iter().all(|s| s == "healthy") {
                return started.elapsed();
            }
            assert!(
                started.elapsed() < Duration::from_secs(180),
                "{service} not healthy in time: {states:?}\n{}",
                self.run(&["logs", "--no-color", service])
            );
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    /// `http://127.0.0.1:PORT` of replica `index` (1-based) of `service`.
    fn url(&self, service: &str, index: usize) -> String {
        let out = self.run(&["port", "--index", &index.to_string(), service, "8080"]);
        let port = out.trim().rsplit(':').next().unwrap().to_string();
        format!("http://127.0.0.1:{port}")
    }

    fn leftovers(&self) -> Vec<String> {
        let label = format!("label=com.docker.compose.project={}", self.project);
        let mut left = Vec::new();
        for kind in [
            &["ps", "-aq", "--filter"][..],
            &["volume", "ls", "-q", "--filter"],
            &["network", "ls", "-q", "--filter"],
        ] {
            let out = run_ok(Command::new("docker").args(kind).arg(&label));
            left.extend(out.lines().filter(|l| !l.is_empty()).map(str::to_string));
        }
        left
    }
}

impl Drop for Stack {
    fn drop(&mut self) {
        let _ = self
            .cmd(&["down", "-v", "--remove-orphans", "-t", "5"])
            .output();
    }
}

fn inspect(id: &str, format: &str) -> String {
    run_ok(Command::new("docker").args(["inspect", "-f", format, id]))
        .trim()
        .to_string()
}

fn timed<T>(what: &str, timings: &mut Vec<(String, f64)>, f: impl FnOnce() -> T) -> T {
    let started = Instant::now();
    let out = f();
    let s = started.elapsed().as_secs_f64();
    eprintln!("[compose] {what}: {s:.1} s");
    timings.push((what.to_string(), s));
    out
}

fn embed(client: &reqwest::blocking::Client, url: &str, body: &Value) -> (u16, Value) {
    let r = client
        .post(format!("{url}/v1/embed"))
        .bearer_auth(API_KEY)
        .json(body)
        .send()
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().unwrap_or(Value::Null))
}

/// The hub cache (HF_HOME layout) holding the tiny DINOv2 as `REPO_ID`.
fn seed_folder(dir: &Path) -> PathBuf {
    let home = dir.join("hf-seed");
    put_in_hub_cache(&home, REPO_ID, &tiny_models().join("dinov2"), COMMIT);
    home
}

/// Opens every file and folder under `dir` to the containers' user.
fn open_to_all(dir: &Path) {
    run_ok(Command::new("chmod").args(["-R", "a+rwX"]).arg(dir));
}

#[test]
fn compose_stack_serves_drains_restarts_and_survives_a_killed_replica() {
    if let Err(why) = docker_engine() {
        eprintln!("SKIPPED compose test: no Docker engine here ({why})");
        return;
    }
    let mut timings = Vec::new();
    let total = Instant::now();
    let bin_dir = bin_path("embed-server").parent().unwrap().to_path_buf();
    timed("images (scripts/docker-images.sh)", &mut timings, || {
        run_ok(Command::new(workspace_root().join("scripts/docker-images.sh")).arg(&bin_dir))
    });

    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    let project = format!("promptlam-test-{}-{nanos}", std::process::id());
    let dir = std::env::temp_dir().join(&project);
    std::fs::create_dir_all(&dir).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let env = |key: Option<&str>| -> Vec<(String, String)> {
        let key = key.map(|k| ("EMBED_SERVER_API_KEY", k));
        [
            ("EMBED_SERVER_MODEL", REPO_ID),
            ("HF_HUB_OFFLINE", "1"),
            ("EMBED_SERVER_PORT", &port.to_string()),
            // One item per forward, so a burst of requests takes a while.
            ("EMBED_SERVER_MAX_BATCH_SIZE", "1"),
            ("PROMPTLAM_HEALTH_INTERVAL", "1s"),
            ("PROMPTLAM_WORK", dir.to_str().unwrap()),
        ]
        .into_iter()
        .chain(key)
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
    };
    let mut stack = Stack {
        program: compose_program(),
        project,
        env: env(Some(API_KEY)),
    };

    // The hub cache volume, filled as a download would fill it.
    let seed = seed_folder(&dir);
    open_to_all(&dir);
    let mount = format!("{}:/seed:ro", seed.display());
    stack.run(&[
        "run",
        "--rm",
        "-T",
        "--no-deps",
        "-v",
        &mount,
        "--entrypoint",
        "cp",
        "embed-server",
        "-r",
        "/seed/hub",
        "/data/hf/",
    ]);

    timed("embed-server up until healthy", &mut timings, || {
        stack.run(&["up", "-d", "embed-server"]);
        stack.wait_healthy("embed-server", 1)
    });
    let url = stack.url("embed-server", 1);
    let client = reqwest::blocking::Client::new();

    // The key from the environment is enforced.
    let info = client.get(format!("{url}/info")).send().unwrap();
    assert_eq!(info.status(), 401);
    let info: Value = client
        .get(format!("{url}/info"))
        .bearer_auth(API_KEY)
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(info["model"]["name"], REPO_ID);
    assert_eq!(info["model"]["revision"], "main");

    // The container's vectors are the host binary's.
    let body = json!({"items": [
        {"image": png_b64(33, 21, 4)}, {"image": png_b64(64, 48, 9)}
    ], "layer": -2});
    let (status, in_container) = embed(&client, &url, &body);
    assert_eq!(status, 200, "{in_container}");
    let host = Server::start(&[
        "--model",
        tiny_models().join("dinov2").to_str().unwrap(),
        "--api-key",
        API_KEY,
        "--max-batch-size",
        "1",
    ]);
    let (status, on_host) = embed(&client, &host.base_url, &body);
    assert_eq!(status, 200);
    drop(host);
    for i in 0..2 {
        let diff = max_abs_diff(
            &in_container["data"][i]["embedding"],
            &on_host["data"][i]["embedding"],
        );
        assert!(
            diff <= 1e-6,
            "item {i}: container and host differ by {diff}"
        );
    }

    // `compose stop` while requests are in flight: all of them finish.
    let (tx, rx) = mpsc::channel();
    // 4 x 120 items, within the server's 512 queued items.
    let burst: Vec<_> = (0..4)
        .map(|t| {
            let (url, tx) = (url.clone(), tx.clone());
            std::thread::spawn(move || {
                let items: Vec<Value> = (0..120)
                    .map(|i| json!({"image": png_b64(40, 40, (t * 120 + i) as u8)}))
                    .collect();
                let client = reqwest::blocking::Client::new();
                let (status, _) = embed(&client, &url, &json!({ "items": items }));
                tx.send((status, Instant::now())).unwrap();
            })
        })
        .collect();
    drop(tx);
    std::thread::sleep(Duration::from_millis(300));
    let stop_started = Instant::now();
    timed("compose stop (draining)", &mut timings, || {
        stack.run(&["stop", "-t", "40", "embed-server"])
    });
    for t in burst {
        t.join().unwrap();
    }
    let done: Vec<(u16, Instant)> = rx.iter().collect();
    assert_eq!(done.len(), 4);
    assert!(done.iter().all(|(s, _)| *s == 200), "{done:?}");
    assert!(
        done.iter().any(|(_, at)| *at > stop_started),
        "every request had finished before the stop: the burst was too small to test draining"
    );
    let logs = stack.run(&["logs", "--no-color", "embed-server"]);
    assert!(logs.contains("draining in-flight requests"), "{logs}");

    // A restart serves from the cache volume, offline.
    timed("restart until healthy", &mut timings, || {
        stack.run(&["up", "-d", "embed-server"]);
        stack.wait_healthy("embed-server", 1)
    });
    let url = stack.url("embed-server", 1);
    let (status, again) = embed(&client, &url, &body);
    assert_eq!(status, 200);
    assert_eq!(again["model"], REPO_ID);
    assert!(
        max_abs_diff(
            &again["data"][0]["embedding"],
            &in_container["data"][0]["embedding"]
        ) <= 1e-6
    );

    // Two replicas (no key: the trainer's client sends none) and the
    // trainer in a container beside them.
    stack.env = env(None);
    timed("2 replicas up until healthy", &mut timings, || {
        stack.run(&["up", "-d", "--scale", "embed-replica=2", "embed-replica"]);
        stack.wait_healthy("embed-replica", 2)
    });
    let replicas = stack.containers("embed-replica");
    let servers: Vec<String> = replicas
        .iter()
        .map(|id| {
            let name = inspect(id, "{{.Name}}");
            format!("http://{}:8080", name.trim_start_matches('/'))
        })
        .collect();
    let data = dir.join("cut.h5");
    collect_dataset(&data, 4, 2, 30, "procedural", 2);
    let reference = dir.join("whole.h5");
    std::fs::copy(&data, &reference).unwrap();
    open_to_all(&dir);
    let encode = |file: &str, batch: &str| -> Command {
        let mut args = vec!["run", "--rm", "-T", "-e", "NO_COLOR=1"];
        args.extend(["-e", "RUST_LOG=info,promptlam_trainer=debug", "trainer"]);
        args.extend(["encode", "--data", file, "--batch-size", batch]);
        for s in &servers {
            args.extend(["--server", s.as_str()]);
        }
        stack.cmd(&args)
    };

    let whole: Value = timed("trainer encode, uninterrupted", &mut timings, || {
        serde_json::from_str(&run_ok(&mut encode("/data/work/whole.h5", "4"))).unwrap()
    });
    assert_eq!(whole["trajectories_encoded"], 6);

    // One frame per request, so the run lasts long enough to be cut; the
    // first replica is killed once the first trajectory is stored.
    let started = Instant::now();
    let mut child = ChildGuard(
        encode("/data/work/cut.h5", "1")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let stderr = BufReader::new(child.0.stderr.take().unwrap());
    let (tx, rx) = mpsc::channel();
    let logger = std::thread::spawn(move || {
        for line in stderr.lines().map_while(Result::ok) {
            eprintln!("[encode] {line}");
            let _ = tx.send(line);
        }
    });
    let mut log = Vec::new();
    while !log.iter().any(|l: &String| l.contains("written")) {
        log.push(
            rx.recv_timeout(Duration::from_secs(120))
                .expect("encode stored no trajectory in time"),
        );
    }
    run_ok(Command::new("docker").args(["kill", &replicas[0]]));
    let mut stdout = String::new();
    std::io::Read::read_to_string(&mut child.0.stdout.take().unwrap(), &mut stdout).unwrap();
    let status = child.0.wait().unwrap();
    logger.join().unwrap();
    log.extend(rx.try_iter());
    timings.push((
        "trainer encode, one replica killed".into(),
        started.elapsed().as_secs_f64(),
    ));
    assert!(status.success(), "the encode failed after the kill");
    assert!(
        log.iter().any(|l| l.contains("retrying")),
        "the encode never saw the replica go"
    );
    let cut: Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(cut["key"], whole["key"]);
    assert_eq!(cut["trajectories_encoded"], 6);
    let key = cut["key"].as_str().unwrap();
    let (a, b) = (
        stored_embeddings(&data, key),
        stored_embeddings(&reference, key),
    );
    assert_eq!(a.len(), 6);
    for ((at, shape, x), (at_b, shape_b, y)) in a.iter().zip(&b) {
        assert_eq!((at, shape), (at_b, shape_b));
        let worst = x
            .iter()
            .zip(y)
            .map(|(p, q)| (p - q).abs())
            .fold(0f32, f32::max);
        assert!(worst <= 1e-6, "{at}: differs by {worst}");
    }

    timed("compose down -v", &mut timings, || {
        stack.run(&["down", "-v", "--remove-orphans", "-t", "10"])
    });
    let left = stack.leftovers();
    assert!(left.is_empty(), "left behind: {left:?}");
    std::fs::remove_dir_all(&dir).unwrap();
    eprintln!(
        "[compose] timings: {}; total {:.0} s",
        timings
            .iter()
            .map(|(w, s)| format!("{w} {s:.1} s"))
            .collect::<Vec<_>>()
            .join(", "),
        total.elapsed().as_secs_f64()
    );
}
