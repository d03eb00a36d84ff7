//! A small HTTP/1.0 client over a real loopback socket for the dashboard's tests: one request
//! per connection, the answer read to its end (HTTP/1.0, so no chunked framing), and a reader of
//! server-sent events.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{bail, Context as _};
use tokio::io::{AsyncBufReadExt as _, AsyncReadExt as _, AsyncWriteExt as _, BufReader};
use tokio::net::TcpStream;

/// An answer: status, headers (names lower-case) and body.
#[derive(Debug)]
pub struct HttpResponse {
    /// The status code.
    pub status: u16,
    /// Header names (lower-case) and values, in order.
    pub headers: Vec<(String, String)>,
    /// The body.
    pub body: Vec<u8>,
}

impl HttpResponse {
    /// The first header named `name` (lower-case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_str())
    }

    /// The body as JSON.
    pub fn json(&self) -> anyhow::Result<serde_json::Value> {
        serde_json::from_slice(&self.body).with_context(|| {
            format!(
                "a JSON body (status {}): {}",
                self.status,
                String::from_utf8_lossy(&self.body)
            )
        })
    }

    /// The session cookie's `name=value` from `Set-Cookie`.
    pub fn cookie(&self) -> Option<String> {
        self.header("set-cookie")
            .and_then(|c| c.split(';').next())
            .map(str::to_string)
    }
}

/// One request: `headers` as `(name, value)`; a body is sent with its length.
pub async fn request(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &[u8],
) -> anyhow::Result<HttpResponse> {
    let mut stream = send(addr, method, path, headers, body).await?;
    let mut raw = Vec::new();
    tokio::time::timeout(Duration::from_secs(60), stream.read_to_end(&mut raw))
        .await
        .context("the answer timed out")??;
    parse(&raw)
}

/// A JSON request (`Content-Type: application/json`) with an optional cookie.
pub async fn json(
    addr: SocketAddr,
    method: &str,
    path: &str,
    cookie: Option<&str>,
    body: &serde_json::Value,
) -> anyhow::Result<HttpResponse> {
    let text = body.to_string();
    let mut headers = vec![("Content-Type", "application/json")];
    if let Some(c) = cookie {
        headers.push(("Cookie", c));
    }
    request(addr, method, path, &headers, text.as_bytes()).await
}

/// A GET with an optional cookie.
pub async fn get(
    addr: SocketAddr,
    path: &str,
    cookie: Option<&str>,
) -> anyhow::Result<HttpResponse> {
    let headers: Vec<(&str, &str)> = cookie.map(|c| ("Cookie", c)).into_iter().collect();
    request(addr, "GET", path, &headers, b"").await
}

async fn send(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &[u8],
) -> anyhow::Result<TcpStream> {
    let mut stream = TcpStream::connect(addr)
        .await
        .with_context(|| format!("connecting to {addr}"))?;
    let mut head = format!("{method} {path} HTTP/1.0\r\nHost: {addr}\r\n");
    for (name, value) in headers {
        head.push_str(&format!("{name}: {value}\r\n"));
    }
    head.push_str(&format!("Content-Length: {}\r\n\r\n", body.len()));
    stream.write_all(head.as_bytes()).await?;
    stream.write_all(body).await?;
    Ok(stream)
}

fn parse_head(text: &str) -> anyhow::Result<(u16, Vec<(String, String)>)> {
    let mut lines = text.split("\r\n");
    let status_line = lines.next().unwrap_or("");
    let status: u16 = status_line
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .with_context(|| format!("a status line, got {status_line:?}"))?;
    let headers = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(n, v)| (n.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    Ok((status, headers))
}

fn parse(raw: &[u8]) -> anyhow::Result<HttpResponse> {
    let Some(end) = raw.windows(4).position(|w| w == b"\r\n\r\n") else {
        bail!("no end of headers in {:?}", String::from_utf8_lossy(raw));
    };
    let (status, headers) = parse_head(&String::from_utf8_lossy(&raw[..end]))?;
    Ok(HttpResponse {
        status,
        headers,
        body: raw[end + 4..].to_vec(),
    })
}

/// One server-sent event: its `event:` name and its `data:`.
#[derive(Clone, Debug)]
pub struct SseEvent {
    /// The event name (`message` when none was given).
    pub event: String,
    /// Its data lines, joined by newlines.
    pub data: String,
}

/// An open server-sent event stream.
pub struct SseStream {
    reader: BufReader<TcpStream>,
    /// The answer's status.
    pub status: u16,
}

impl SseStream {
    /// Opens `path` with an optional cookie.
    pub async fn open(addr: SocketAddr, path: &str, cookie: Option<&str>) -> anyhow::Result<Self> {
        let mut headers = vec![("Accept", "text/event-stream")];
        if let Some(c) = cookie {
            headers.push(("Cookie", c));
        }
        let stream = send(addr, "GET", path, &headers, b"").await?;
        let mut reader = BufReader::new(stream);
        let mut head = String::new();
        loop {
            let mut line = String::new();
            if reader.read_line(&mut line).await? == 0 {
                bail!("the stream closed before its headers ended: {head:?}");
            }
            if line == "\r\n" {
                break;
            }
            head.push_str(&line);
        }
        let (status, _) = parse_head(&head)?;
        Ok(Self { reader, status })
    }

    /// The next event, skipping comments (keep-alives); `None` at the end of the stream.
    pub async fn next(&mut self) -> anyhow::Result<Option<SseEvent>> {
        let (mut event, mut data) = (String::new(), Vec::<String>::new());
        loop {
            let mut line = String::new();
            if self.reader.read_line(&mut line).await? == 0 {
                return Ok(None);
            }
            let line = line.trim_end_matches(['\r', '\n']);
            if line.is_empty() {
                if event.is_empty() && data.is_empty() {
                    continue;
                }
                let event = if event.is_empty() {
                    "message".into()
                } else {
                    event
                };
                return Ok(Some(SseEvent {
                    event,
                    data: data.join("\n"),
                }));
            }
            if let Some(v) = line.strip_prefix("event:") {
                event = v.trim().to_string();
            } else if let Some(v) = line.strip_prefix("data:") {
                data.push(v.strip_prefix(' ').unwrap_or(v).to_string());
            }
        }
    }
}
