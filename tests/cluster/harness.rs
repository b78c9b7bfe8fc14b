//! The cluster test's harness: NGINX and moto found or installed, the
//! replicas started, killed and restarted, their health and metrics.

use super::common::free_port;
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub(crate) fn target_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("target")
}

pub(crate) fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .map(|o| o.stdout.starts_with(b"0\n"))
        .unwrap_or(false)
}

/// The nginx binary, installed from Debian's packages when missing.
pub(crate) fn nginx() -> PathBuf {
    if let Ok(p) = std::env::var("VISAGE_NGINX") {
        return PathBuf::from(p);
    }
    let p = PathBuf::from("/usr/sbin/nginx");
    if !p.exists() {
        assert!(
            is_root(),
            "nginx is missing: install Debian's nginx-light (apt-get install nginx-light) or set VISAGE_NGINX"
        );
        let st = Command::new("sh")
            .args([
                "-c",
                "apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nginx-light >/dev/null",
            ])
            .status()
            .expect("apt-get is needed to install nginx");
        assert!(
            st.success() && p.exists(),
            "apt-get install nginx-light failed"
        );
    }
    p
}

pub(crate) const MOTO: &str = "moto[server]==5.2.7";

/// moto's server, installed into `target/moto` when missing.
pub(crate) fn moto_server() -> PathBuf {
    let venv = target_dir().join("moto");
    let bin = venv.join("bin").join("moto_server");
    if !bin.exists() {
        let st = Command::new("python3")
            .args(["-m", "venv"])
            .arg(&venv)
            .status()
            .expect("python3 is needed for moto");
        assert!(st.success(), "python3 -m venv failed");
        let st = Command::new(venv.join("bin").join("pip"))
            .args(["install", "-q", MOTO])
            .status()
            .expect("pip");
        assert!(st.success(), "pip install {MOTO} failed");
    }
    bin
}

/// A child process killed when dropped.
pub(crate) struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// NGINX as a foreground master, stopped (with its workers) when dropped.
pub(crate) struct Nginx {
    pub(crate) child: Child,
    pub(crate) port: u16,
}

impl Drop for Nginx {
    fn drop(&mut self) {
        // SIGTERM: the master takes its workers down with it
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let _ = self.child.wait();
    }
}

/// `deploy/nginx.conf` with its replicas replaced by `ports` and its
/// listen port by `listen`.
pub(crate) fn nginx_conf(ports: &[u16], listen: u16) -> String {
    let conf =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/nginx.conf"))
            .expect("deploy/nginx.conf");
    let (head, rest) = conf
        .split_once("# BEGIN replicas\n")
        .expect("a BEGIN replicas line");
    let (_, tail) = rest
        .split_once("# END replicas\n")
        .expect("an END replicas line");
    let mut servers = String::new();
    for p in ports {
        writeln!(
            servers,
            "        server 127.0.0.1:{p} max_fails=1 fail_timeout=5s;"
        )
        .unwrap();
    }
    let out = format!("{head}{servers}{tail}");
    assert!(out.contains("listen 8080;"));
    out.replace("listen 8080;", &format!("listen 127.0.0.1:{listen};"))
}

/// NGINX in front of `ports`, once it proxies a health check.
pub(crate) async fn start_nginx(dir: &Path, ports: &[u16], client: &reqwest::Client) -> Nginx {
    let port = free_port();
    let prefix = dir.join(format!("nginx-{port}"));
    std::fs::create_dir_all(&prefix).unwrap();
    let conf = prefix.join("nginx.conf");
    std::fs::write(&conf, nginx_conf(ports, port)).unwrap();
    let child = Command::new(nginx())
        .arg("-p")
        .arg(&prefix)
        .arg("-c")
        .arg(&conf)
        .arg("-g")
        .arg(format!(
            "daemon off; pid {}/nginx.pid; error_log {}/error.log warn;",
            prefix.display(),
            prefix.display()
        ))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("nginx starts");
    let t = Instant::now();
    let health = format!("http://127.0.0.1:{port}/healthz");
    while client
        .get(&health)
        .send()
        .await
        .map(|r| r.status() != 200)
        .unwrap_or(true)
    {
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "nginx did not start; see {}",
            prefix.display()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    Nginx { child, port }
}

/// Where the replicas keep definitions.
#[derive(Clone)]
pub(crate) enum Backend {
    S3 { endpoint: String, url: String },
    Dir(PathBuf),
}

pub(crate) struct Cluster {
    pub(crate) dir: PathBuf,
    pub(crate) backend: Backend,
    pub(crate) ports: Vec<u16>,
    pub(crate) replicas: Vec<Option<Proc>>,
    pub(crate) client: reqwest::Client,
    pub(crate) _moto: Option<Proc>,
}

impl Cluster {
    pub(crate) async fn start(name: &str, s3: bool) -> Cluster {
        let dir =
            std::env::temp_dir().join(format!("visage-cluster-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        // keys on: the scenario runs as an admin of tenant "ops" (it reads
        // /metrics and every replica's list); tenant "globex" checks that it
        // sees none of it on any replica
        std::fs::write(
            dir.join("keys"),
            format!(
                "ops admin {}\nglobex user {}\n",
                sha256_hex(ADMIN_KEY),
                sha256_hex(OTHER_KEY)
            ),
        )
        .unwrap();
        let client = keyed_client(ADMIN_KEY);
        let (backend, moto) = if s3 {
            let port = free_port();
            let moto = Proc(
                Command::new(moto_server())
                    .args(["-H", "127.0.0.1", "-p", &port.to_string()])
                    .stdout(Stdio::null())
                    .stderr(Stdio::null())
                    .spawn()
                    .expect("moto_server starts"),
            );
            let endpoint = format!("http://127.0.0.1:{port}");
            let t = Instant::now();
            // moto accepts an unsigned bucket creation
            loop {
                if let Ok(r) = reqwest::Client::new()
                    .put(format!("{endpoint}/visage"))
                    .send()
                    .await
                    && r.status().is_success()
                {
                    break;
                }
                assert!(t.elapsed() < Duration::from_secs(60), "moto did not start");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            (
                Backend::S3 {
                    endpoint,
                    url: format!("s3://visage/{name}"),
                },
                Some(moto),
            )
        } else {
            (Backend::Dir(dir.join("store")), None)
        };
        let ports: Vec<u16> = (0..3).map(|_| free_port()).collect();
        let mut c = Cluster {
            dir,
            backend,
            replicas: Vec::new(),
            ports,
            client,
            _moto: moto,
        };
        for k in 0..3 {
            let p = c.spawn(k);
            c.replicas.push(Some(p));
        }
        for k in 0..3 {
            c.wait_healthy(k).await;
        }
        c
    }

    pub(crate) fn spawn(&self, k: usize) -> Proc {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_visage"));
        cmd.env("VISAGE_ADDR", format!("127.0.0.1:{}", self.ports[k]))
            .env("VISAGE_API_KEYS_FILE", self.dir.join("keys"))
            .env("VISAGE_SAMPLE_VERTICES", "600")
            .env("VISAGE_MAX_CONCURRENT_SOLVES", "1")
            .env("VISAGE_STORE_RECHECK_MS", "500")
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(
                std::fs::File::create(self.dir.join(format!("replica-{k}.log")))
                    .map(Stdio::from)
                    .unwrap_or_else(|_| Stdio::null()),
            );
        match &self.backend {
            Backend::S3 { endpoint, url } => {
                cmd.env("VISAGE_STORE", url)
                    .env("AWS_ENDPOINT_URL", endpoint)
                    .env("AWS_ALLOW_HTTP", "true")
                    .env("AWS_ACCESS_KEY_ID", "visage")
                    .env("AWS_SECRET_ACCESS_KEY", "visage-secret")
                    .env("AWS_DEFAULT_REGION", "us-east-1");
            }
            Backend::Dir(d) => {
                cmd.env("VISAGE_STORE", format!("file://{}", d.display()));
            }
        }
        Proc(cmd.spawn().expect("the visage binary"))
    }

    pub(crate) fn replica_url(&self, k: usize, path: &str) -> String {
        format!("http://127.0.0.1:{}{path}", self.ports[k])
    }

    pub(crate) async fn wait_healthy(&self, k: usize) {
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(60) {
            if let Ok(r) = self.client.get(self.replica_url(k, "/readyz")).send().await
                && r.status() == 200
            {
                return;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("replica {k} did not start; see {}", self.dir.display());
    }

    pub(crate) fn kill(&mut self, k: usize) {
        if let Some(mut p) = self.replicas[k].take() {
            // kill -9
            p.0.kill().unwrap();
            p.0.wait().unwrap();
            std::mem::forget(p);
        }
    }

    /// Session ids whose factor replica `k` holds now.
    pub(crate) async fn held(&self, k: usize) -> Vec<String> {
        let v: Value = self
            .client
            .get(self.replica_url(k, "/v1/sessions"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        v["sessions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["id"].as_str().unwrap().to_string())
            .collect()
    }

    pub(crate) async fn metric(&self, k: usize, name: &str) -> f64 {
        let text = self
            .client
            .get(self.replica_url(k, "/metrics"))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        text.lines()
            .filter(|l| l.starts_with(name))
            .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .sum()
    }
}

pub(crate) const ADMIN_KEY: &str = "cluster-admin-key";
pub(crate) const OTHER_KEY: &str = "cluster-other-tenant-key";

pub(crate) fn sha256_hex(s: &str) -> String {
    ring::digest::digest(&ring::digest::SHA256, s.as_bytes())
        .as_ref()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// A client that sends `key` on every request.
pub(crate) fn keyed_client(key: &str) -> reqwest::Client {
    let mut headers = reqwest::header::HeaderMap::new();
    headers.insert(
        reqwest::header::AUTHORIZATION,
        reqwest::header::HeaderValue::from_str(&format!("Bearer {key}")).unwrap(),
    );
    reqwest::Client::builder()
        .timeout(Duration::from_secs(60))
        .default_headers(headers)
        .build()
        .unwrap()
}
