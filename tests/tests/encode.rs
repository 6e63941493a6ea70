//! `trainer encode` end to end with the real binaries: a tiny dataset from
//! `promptlam-env collect`, embed-server on the tiny DINOv2, the server
//! killed mid-run and restarted on its port (the encode retries and
//! finishes, with the same vectors as an uninterrupted run), a rerun that
//! skips everything, and a LAPO+VLM pipeline on the stored key.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use promptlam_tests::{
    ChildGuard, Server, bin_path, collect_dataset as collect, run_ok as run,
    stored_embeddings as embeddings, tiny_models,
};

fn json(text: &str) -> serde_json::Value {
    serde_json::from_str(text).unwrap_or_else(|e| panic!("{e}: {text}"))
}

/// `trainer encode` of `data` with `representation` (`--layer`, `--source`,
/// `--reduce` flags).
fn encode_with(
    data: &Path,
    server: &str,
    batch: usize,
    concurrency: usize,
    representation: &[&str],
) -> Command {
    let mut cmd = Command::new(bin_path("trainer"));
    cmd.args(["encode", "--data"])
        .arg(data)
        .args(["--server", server])
        .args(representation)
        .args(["--batch-size", &batch.to_string()])
        .args(["--concurrency", &concurrency.to_string()])
        .env("NO_COLOR", "1");
    cmd
}

fn encode_cmd(data: &Path, server: &str, batch: usize, concurrency: usize) -> Command {
    let paper_best = ["--layer", "-2", "--source", "prompt", "--reduce", "mean"];
    encode_with(data, server, batch, concurrency, &paper_best)
}

#[test]
fn encode_survives_a_server_restart_and_feeds_the_pipeline() {
    let dir = std::env::temp_dir().join(format!("encode-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let dinov2 = tiny_models().join("dinov2");
    let server_args = ["--model", dinov2.to_str().unwrap(), "--max-batch-size", "8"];
    let mut server = Server::start(&server_args);
    let port = server.port();
    let info = server.get_json("/info");
    let hidden = info["model"]["hidden_size"].as_u64().unwrap() as usize;

    let data = dir.join("reach.h5");
    collect(&data, 4, 2, 30, "procedural", 2);
    let reference = dir.join("reference.h5");
    let fresh = dir.join("fresh.h5");
    std::fs::copy(&data, &reference).unwrap();
    std::fs::copy(&data, &fresh).unwrap();

    // One frame per request, so the run lasts long enough to be cut; the
    // server is killed once the first trajectory is stored.
    let mut child = ChildGuard(
        encode_cmd(&data, &server.base_url, 1, 1)
            .env("RUST_LOG", "info,promptlam_trainer=debug")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let stderr = BufReader::new(child.0.stderr.take().unwrap());
    let (tx, rx) = std::sync::mpsc::channel();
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
    server.process.0.kill().unwrap();
    server.process.0.wait().unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let server = Server::start_on(port, &server_args, &[]);
    let mut stdout = String::new();
    let mut pipe = child.0.stdout.take().unwrap();
    std::io::Read::read_to_string(&mut pipe, &mut stdout).unwrap();
    let status = child.0.wait().unwrap();
    logger.join().unwrap();
    log.extend(rx.try_iter());
    assert!(status.success(), "encode failed after the restart");
    assert!(
        log.iter().any(|l| l.contains("retrying")),
        "the encode saw the server go away"
    );
    let summary = json(&stdout);
    let key = summary["key"].as_str().unwrap().to_string();
    assert!(
        key.starts_with("dinov2__noprompt__layer-2-prompt-mean-"),
        "{key}"
    );
    assert_eq!(summary["target"], format!("embedding:{key}"));
    assert_eq!(summary["trajectories_encoded"], 6);
    assert_eq!(summary["frames"], 6 * 31);

    // An uninterrupted run, batched and concurrent, gives the same vectors.
    let again = json(&run(&mut encode_cmd(&reference, &server.base_url, 8, 3)));
    assert_eq!(again["key"], key.as_str());
    let (cut, whole) = (embeddings(&data, &key), embeddings(&reference, &key));
    assert_eq!(cut.len(), 6);
    for ((at, shape, a), (_, _, b)) in cut.iter().zip(&whole) {
        assert_eq!(shape, &[31, hidden], "{at}");
        let worst = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(worst <= 1e-6, "{at}: differs by {worst}");
    }
    {
        // Closed before the next writer opens the file (HDF5 locks it).
        let file = hdf5::File::open(&data).unwrap();
        let ds = file
            .dataset(&format!("unlabeled/traj_00000/embeddings/{key}"))
            .unwrap();
        let layer: i64 = ds.attr("layer").unwrap().read_scalar().unwrap();
        assert_eq!(layer, -2);
        let size: Vec<u64> = ds.attr("image_size").unwrap().read_raw().unwrap();
        assert_eq!(
            size,
            [
                info["model"]["image_size"]["height"].as_u64().unwrap(),
                info["model"]["image_size"]["width"].as_u64().unwrap()
            ]
        );
    }

    // A rerun finds everything done.
    let rerun = json(&run(&mut encode_cmd(&data, &server.base_url, 4, 2)));
    assert_eq!(rerun["trajectories_encoded"], 0);
    assert_eq!(rerun["trajectories_skipped"], 6);

    // LAPO+VLM on the stored key, and on a dataset without it, where the
    // pipeline encodes first (`embedding:auto` derives the same key).
    let tiny = [
        "general.frame_stack=2",
        "general.eval_episodes=1",
        "general.eval_max_steps=20",
        "lam.idm_encoder_scale=1",
        "lam.idm_encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
        "lam.fdm_encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
        "lam.latent_action_dim=16",
        "lam.fdm_hidden_dim=32",
        "lam.num_epochs=1",
        "bc.encoder_scale=1",
        "bc.encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
        "bc.num_epochs=1",
        "decoder.num_labeled_trajectories=[1]",
        "decoder.total_updates=20",
    ];
    let pipeline = |data: &Path, run_dir: &PathBuf, extra: &[&str]| {
        let mut cmd = Command::new(bin_path("trainer"));
        cmd.args([
            "pipeline",
            "--device",
            "cpu",
            "--preset",
            "lapo-vlm",
            "--dataset",
        ])
        .arg(data)
        .arg("--run-dir")
        .arg(run_dir)
        .args(extra);
        for set in tiny {
            cmd.args(["--set", set]);
        }
        run(&mut cmd);
    };
    let runs = [dir.join("run-key"), dir.join("run-auto")];
    let target = format!("lam.target=embedding:{key}");
    pipeline(&data, &runs[0], &["--set", &target]);
    pipeline(
        &fresh,
        &runs[1],
        &["--target", "embedding:auto", "--server", &server.base_url],
    );
    assert_eq!(embeddings(&fresh, &key).len(), 6, "the pipeline encoded");
    for run_dir in &runs {
        let lam = json(&std::fs::read_to_string(run_dir.join("lam_summary.json")).unwrap());
        let probe = lam["final_probe_mse"].as_f64().unwrap();
        assert!(probe.is_finite() && probe > 0.0, "{lam}");
        let config = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
        assert!(config.contains(&format!("embedding:{key}")), "{config}");
        let eval = json(&std::fs::read_to_string(run_dir.join("eval.json")).unwrap());
        assert_eq!(eval.as_array().map(Vec::len), Some(1));
        let md = std::fs::read_to_string(run_dir.join("report/report.md")).unwrap();
        assert!(md.contains("IQM"), "{md}");
    }
    drop(server);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn encode_sizes_its_batches_by_the_servers_limits() {
    let dir = std::env::temp_dir().join(format!("encode-limits-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let dinov2 = tiny_models().join("dinov2");
    // 32 frames per request can never fit a server that admits 4 items.
    let server = Server::start(&[
        "--model",
        dinov2.to_str().unwrap(),
        "--max-queued-items",
        "4",
    ]);
    assert_eq!(
        server.get_json("/info")["limits"]["max_items_per_request"],
        4
    );
    let data = dir.join("reach.h5");
    collect(&data, 2, 1, 10, "none", 3);
    // One request in flight and no retry: only requests that fit succeed.
    let out = encode_cmd(&data, &server.base_url, 32, 1)
        .args(["--max-attempts", "1"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("using its limit"), "{stderr}");
    let summary = json(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(summary["trajectories_encoded"], 3);
    assert_eq!(summary["frames"], 3 * 11);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn several_representations_come_from_one_pass_with_one_key_each() {
    let dir = std::env::temp_dir().join(format!("encode-multi-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let dinov2 = tiny_models().join("dinov2");
    let server = Server::start(&["--model", dinov2.to_str().unwrap()]);
    let data = dir.join("reach.h5");
    collect(&data, 2, 1, 10, "procedural", 4);
    let single = dir.join("single.h5");
    std::fs::copy(&data, &single).unwrap();
    let grid = ["--layer", "-1,-2", "--reduce", "mean,last"];
    let mut multi = encode_with(&data, &server.base_url, 8, 2, &grid);
    let summary = json(&run(&mut multi));
    let keys: Vec<String> = summary["keys"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k.as_str().unwrap().to_string())
        .collect();
    assert_eq!(keys.len(), 4, "{summary}");
    let frames = 3 * 11;
    let passes = |server: &Server| -> u64 {
        let text = reqwest::blocking::get(server.url("/metrics"))
            .and_then(|r| r.text())
            .unwrap();
        text.lines()
            .find_map(|l| l.strip_prefix("embed_server_item_passes_total{pass=\"forward\"} "))
            .map_or(0, |v| v.parse().unwrap())
    };
    assert_eq!(
        passes(&server),
        frames,
        "one forward per frame for four keys"
    );
    // Each key holds what a single-representation encode stores.
    for (k, (layer, reduce)) in [
        ("-1", "mean"),
        ("-1", "last"),
        ("-2", "mean"),
        ("-2", "last"),
    ]
    .into_iter()
    .enumerate()
    {
        let mut one = encode_with(
            &single,
            &server.base_url,
            8,
            2,
            &["--layer", layer, "--reduce", reduce],
        );
        let alone = json(&run(&mut one));
        assert_eq!(alone["key"], keys[k].as_str(), "layer {layer} {reduce}");
        for ((at, shape, a), (_, _, b)) in embeddings(&data, &keys[k])
            .iter()
            .zip(&embeddings(&single, &keys[k]))
        {
            assert_eq!(shape[0], 11, "{at}");
            let worst = a
                .iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max);
            assert!(worst <= 1e-6, "{at} {layer} {reduce}: {worst}");
        }
    }
    // A rerun finds every key and sends nothing.
    let before = passes(&server);
    let mut again = encode_with(&data, &server.base_url, 8, 2, &grid);
    assert_eq!(json(&run(&mut again))["trajectories_encoded"], 0);
    assert_eq!(passes(&server), before);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn otter_features_are_encoded_with_the_task_instruction() {
    let dir = std::env::temp_dir().join(format!("encode-otter-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let clip = tiny_models().join("clip");
    let server = Server::start(&["--model", clip.to_str().unwrap()]);
    let data = dir.join("reach.h5");
    collect(&data, 1, 1, 6, "procedural", 5);
    let otter = ["--layer", "-1", "--source", "otter", "--reduce", "mean"];
    let mut cmd = encode_with(&data, &server.base_url, 4, 2, &otter);
    // The task's object, short enough for the tiny CLIP's 16 text positions.
    let summary = json(&run(cmd.args(["--prompt", "[task-obj]"])));
    assert_eq!(summary["hidden_size"], 16, "{summary}");
    assert_eq!(summary["prompt"], "goal position", "{summary}");
    let key = summary["key"].as_str().unwrap();
    for (at, shape, values) in embeddings(&data, key) {
        assert_eq!(shape, [7, 16], "{at}");
        assert!(values.iter().all(|v| v.is_finite()), "{at}");
    }
    // The same frames as CLIP's image embeddings: another key, another width.
    let image = ["--layer", "-1", "--source", "prompt", "--reduce", "mean"];
    let plain = json(&run(&mut encode_with(
        &data,
        &server.base_url,
        4,
        2,
        &image,
    )));
    assert_ne!(plain["key"], key);
    assert_eq!(plain["hidden_size"], 32);
    // Without the instruction there is nothing to weight the patches by.
    let out = encode_with(&data, &server.base_url, 4, 2, &otter)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("give --prompt"), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}
