//! The real `openpi-client` package against this server: runs tests/openpi_client_check.py
//! with the interpreter in `AVAVLA_OPENPI_PYTHON` (a Python with `pip install
//! openpi-client`); skipped with a notice when the variable is unset.

mod common;

use std::path::Path;
use std::time::Duration;

use avavla_serve::ServerConfig;
use common::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn real_openpi_client_steps_an_episode() {
    let Ok(python) = std::env::var("AVAVLA_OPENPI_PYTHON") else {
        println!("SKIPPED real_openpi_client_steps_an_episode: AVAVLA_OPENPI_PYTHON is not set (point it at a python with `pip install openpi-client`)");
        return;
    };
    let srv = TestServer::start(tiny_model(), Some(test_stats()), ServerConfig::default()).await;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/openpi_client_check.py");
    let run = tokio::process::Command::new(&python)
        .arg(&script)
        .arg("--port")
        .arg(srv.addr.port().to_string())
        .kill_on_drop(true)
        .output();
    let out = tokio::time::timeout(Duration::from_secs(120), run)
        .await
        .expect("openpi client check finishes within 120 s")
        .unwrap_or_else(|e| panic!("cannot run {python}: {e}"));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    println!("{stdout}{stderr}");
    assert!(
        out.status.success(),
        "{} failed ({}):\n{stdout}\n{stderr}",
        script.display(),
        out.status
    );
    assert!(stdout.contains("openpi-client check OK"), "{stdout}");
    srv.stop().await;
}
