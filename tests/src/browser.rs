//! [`Browser`]: a minimal Chrome DevTools protocol client for the dashboard's browser tests. It
//! starts headless Chromium (Debian's `chromium` package) with a throwaway profile, speaks the
//! protocol over one WebSocket to one page (a flattened target session), and offers what the
//! tests do with a page: navigate, evaluate JavaScript, wait until an expression holds, click with
//! real mouse events, type, set the files of a file input, read cookies, take screenshots and
//! emulate a phone's viewport.
//!
//! The client is synchronous (each command waits for its answer); async tests drive it from
//! `tokio::task::spawn_blocking`. The browser process is killed and reaped when the [`Browser`]
//! is dropped, so a test that fails half-way leaves no process behind; Chromium's helper processes
//! end with it.

use std::collections::VecDeque;
use std::io::{BufRead as _, BufReader};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{mpsc, Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context as _};
use base64::Engine as _;
use serde_json::{json, Value};
use tungstenite::{Message, WebSocket};

/// The environment variable that names the Chromium binary to run instead of `chromium` on the
/// `PATH`.
pub const CHROMIUM_ENV: &str = "SYLVA_CHROMIUM";

/// How long Chromium may take to start and print its DevTools address.
const START_TIMEOUT: Duration = Duration::from_secs(60);

/// How long one protocol command may take to be answered.
const COMMAND_TIMEOUT: Duration = Duration::from_secs(60);

/// How often [`Browser::wait_until`] evaluates its expression.
const POLL_INTERVAL: Duration = Duration::from_millis(50);

/// Lines of Chromium's stderr kept for error messages.
const STDERR_TAIL_LINES: usize = 30;

/// The viewport a page starts with, CSS pixels.
pub const DESKTOP_VIEWPORT: (u32, u32) = (1280, 800);

/// A headless Chromium and one page in it; see the module documentation.
pub struct Browser {
    socket: WebSocket<TcpStream>,
    /// The flattened session of the page every page command goes to.
    session_id: String,
    next_id: u64,
    /// Declared last: the process is killed after the socket is closed.
    process: ChromiumProcess,
}

/// The browser process and its profile folder: killed, reaped, then the folder removed.
struct ChromiumProcess {
    child: Child,
    stderr_tail: Arc<Mutex<VecDeque<String>>>,
    /// Dropped after the process is reaped (fields drop after `Drop::drop`).
    _profile: tempfile::TempDir,
}

impl ChromiumProcess {
    /// The last lines Chromium wrote to stderr, for error messages.
    fn stderr_tail(&self) -> String {
        let tail = self
            .stderr_tail
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        tail.iter().cloned().collect::<Vec<_>>().join("\n")
    }
}

impl Drop for ChromiumProcess {
    fn drop(&mut self) {
        // SIGKILL: the browser's zygotes, renderers and utility processes notice their parent's
        // end and exit by themselves.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The Chromium binary: `$SYLVA_CHROMIUM`, else `chromium` on the `PATH`; an error saying how to
/// install it when there is none.
pub fn chromium_program() -> anyhow::Result<PathBuf> {
    if let Some(program) = std::env::var_os(CHROMIUM_ENV) {
        let program = PathBuf::from(program);
        anyhow::ensure!(
            program.is_file(),
            "{CHROMIUM_ENV}={} names no file",
            program.display()
        );
        return Ok(program);
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .map(|dir| dir.join("chromium"))
        .find(|candidate| candidate.is_file())
        .ok_or_else(|| {
            anyhow!(
                "no `chromium` on the PATH: the dashboard's browser tests drive headless \
                 Chromium. Install Debian's `chromium` package (`apt-get install chromium`; \
                 .ci/run installs it) or set {CHROMIUM_ENV} to a Chromium binary"
            )
        })
}

impl Browser {
    /// [`Self::launch`] for test `test`, as the GPU tests treat a missing adapter: without
    /// Chromium it panics when `CI=true` (CI installs it) and otherwise says the test is skipped
    /// and how to run it, returning `None`. Any other launch failure panics.
    pub fn launch_for(test: &str) -> Option<Browser> {
        if let Err(why) = chromium_program() {
            if std::env::var("CI").as_deref() == Ok("true") {
                panic!("{test}: CI=true and no Chromium: {why:#}");
            }
            eprintln!("SKIPPED {test}: {why:#}");
            return None;
        }
        Some(Self::launch().unwrap_or_else(|e| panic!("{test}: {e:#}")))
    }

    /// Starts headless Chromium with a fresh profile and opens a page on `about:blank` with the
    /// [`DESKTOP_VIEWPORT`].
    pub fn launch() -> anyhow::Result<Browser> {
        let program = chromium_program()?;
        let profile = tempfile::Builder::new()
            .prefix("sylva-chromium-")
            .tempdir()
            .context("making Chromium's profile folder")?;
        let (width, height) = DESKTOP_VIEWPORT;
        let mut child = Command::new(&program)
            .args([
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--remote-debugging-port=0",
                "--no-first-run",
                "--no-default-browser-check",
                "--disable-extensions",
                "--disable-background-networking",
                "--disable-dev-shm-usage",
                "--hide-scrollbars",
                "--mute-audio",
            ])
            .arg(format!("--window-size={width},{height}"))
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg("about:blank")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {}", program.display()))?;
        let stderr = child.stderr.take().expect("stderr was piped at spawn");
        let stderr_tail = Arc::new(Mutex::new(VecDeque::new()));
        let process = ChromiumProcess {
            child,
            stderr_tail: Arc::clone(&stderr_tail),
            _profile: profile,
        };
        // Reads stderr to its end (so that Chromium never blocks on a full pipe), passes on the
        // DevTools address and keeps the last lines.
        let (address_tx, address_rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                if let Some(url) = line.strip_prefix("DevTools listening on ") {
                    let _ = address_tx.send(url.trim().to_string());
                }
                let mut tail = stderr_tail.lock().unwrap_or_else(PoisonError::into_inner);
                if tail.len() == STDERR_TAIL_LINES {
                    tail.pop_front();
                }
                tail.push_back(line);
            }
        });
        let browser_url = address_rx.recv_timeout(START_TIMEOUT).map_err(|_| {
            anyhow!(
                "{} printed no DevTools address within {START_TIMEOUT:?}; its stderr ends:\n{}",
                program.display(),
                process.stderr_tail()
            )
        })?;
        let socket = connect(&browser_url)
            .with_context(|| format!("connecting to Chromium's DevTools at {browser_url}"))?;
        let mut browser = Browser {
            socket,
            session_id: String::new(),
            next_id: 1,
            process,
        };
        let target = browser.send(None, "Target.createTarget", json!({ "url": "about:blank" }))?;
        let target_id = str_at(&target, "/targetId", "Target.createTarget")?;
        let attached = browser.send(
            None,
            "Target.attachToTarget",
            json!({ "targetId": target_id, "flatten": true }),
        )?;
        browser.session_id = str_at(&attached, "/sessionId", "Target.attachToTarget")?;
        browser.call("Page.bringToFront", json!({}))?;
        browser.set_viewport(width, height, 1.0, false)?;
        Ok(browser)
    }

    /// The browser process's id (for tests that check it is gone).
    pub fn pid(&self) -> u32 {
        self.process.child.id()
    }

    /// Sends one protocol command to the page and returns its `result`.
    pub fn call(&mut self, method: &str, params: Value) -> anyhow::Result<Value> {
        let session = self.session_id.clone();
        self.send(Some(&session), method, params)
    }

    /// Sends `method` to the browser (`session` `None`) or to a page session and waits for its
    /// answer, skipping events.
    fn send(
        &mut self,
        session: Option<&str>,
        method: &str,
        params: Value,
    ) -> anyhow::Result<Value> {
        let id = self.next_id;
        self.next_id += 1;
        let mut command = json!({ "id": id, "method": method, "params": params });
        if let Some(session) = session {
            command["sessionId"] = Value::from(session);
        }
        self.socket
            .send(Message::text(command.to_string()))
            .with_context(|| format!("sending {method} to Chromium"))?;
        let deadline = Instant::now() + COMMAND_TIMEOUT;
        loop {
            let message = self.socket.read().with_context(|| {
                format!(
                    "reading Chromium's answer to {method}; its stderr ends:\n{}",
                    self.process.stderr_tail()
                )
            })?;
            let text = match message {
                Message::Text(text) => text,
                Message::Close(frame) => {
                    bail!("Chromium closed the DevTools connection during {method}: {frame:?}")
                }
                _ => continue,
            };
            let answer: Value = serde_json::from_str(text.as_str())
                .with_context(|| format!("Chromium's answer to {method} is not JSON"))?;
            if answer.get("id").and_then(Value::as_u64) != Some(id) {
                anyhow::ensure!(
                    Instant::now() < deadline,
                    "no answer to {method} within {COMMAND_TIMEOUT:?}"
                );
                continue;
            }
            if let Some(error) = answer.get("error") {
                bail!("{method} failed: {error}");
            }
            return Ok(answer.get("result").cloned().unwrap_or(Value::Null));
        }
    }

    /// Opens `url` in the page and waits until its document has loaded.
    pub fn navigate(&mut self, url: &str) -> anyhow::Result<()> {
        let navigated = self.call("Page.navigate", json!({ "url": url }))?;
        if let Some(error) = navigated.get("errorText").and_then(Value::as_str) {
            bail!("navigating to {url} failed: {error}");
        }
        self.wait_until(
            &format!("the page at {url} to load"),
            "document.readyState === 'complete'",
            Duration::from_secs(30),
        )?;
        Ok(())
    }

    /// Evaluates a JavaScript expression in the page (awaiting it if it is a promise) and returns
    /// its value as JSON (`null` for `undefined`); an exception is an error naming it.
    pub fn evaluate(&mut self, expression: &str) -> anyhow::Result<Value> {
        let evaluated = self.call(
            "Runtime.evaluate",
            json!({
                "expression": expression,
                "awaitPromise": true,
                "returnByValue": true,
                "userGesture": true,
            }),
        )?;
        if let Some(exception) = evaluated.get("exceptionDetails") {
            let what = exception
                .pointer("/exception/description")
                .or_else(|| exception.pointer("/exception/value"))
                .or_else(|| exception.get("text"))
                .map_or_else(|| exception.to_string(), display_value);
            bail!("JavaScript threw {what} in `{}`", abbreviate(expression));
        }
        Ok(evaluated
            .pointer("/result/value")
            .cloned()
            .unwrap_or(Value::Null))
    }

    /// Evaluates `expression` every [`POLL_INTERVAL`] until its value is truthy and returns that
    /// value; after `timeout` an error naming `what` it waited for, the expression and its last
    /// value (or error). Errors while polling (a page that is navigating) count as not yet.
    pub fn wait_until(
        &mut self,
        what: &str,
        expression: &str,
        timeout: Duration,
    ) -> anyhow::Result<Value> {
        let deadline = Instant::now() + timeout;
        loop {
            let last = match self.evaluate(expression) {
                Ok(value) if truthy(&value) => return Ok(value),
                Ok(value) => format!("last value {value}"),
                Err(e) => format!("last error: {e:#}"),
            };
            if Instant::now() >= deadline {
                bail!(
                    "timed out after {timeout:?} waiting for {what} (`{}`; {last})",
                    abbreviate(expression)
                );
            }
            std::thread::sleep(POLL_INTERVAL);
        }
    }

    /// Waits until an element matching `selector` is shown (laid out with a non-empty box);
    /// returns nothing useful, fails after `timeout` naming the selector.
    pub fn wait_visible(&mut self, selector: &str, timeout: Duration) -> anyhow::Result<()> {
        self.wait_until(
            &format!("{selector} to be shown"),
            &format!("{VISIBLE_JS}({})", js_string(selector)),
            timeout,
        )?;
        Ok(())
    }

    /// Whether an element matching `selector` is shown now.
    pub fn is_visible(&mut self, selector: &str) -> anyhow::Result<bool> {
        Ok(truthy(&self.evaluate(&format!(
            "{VISIBLE_JS}({})",
            js_string(selector)
        ))?))
    }

    /// Clicks the centre of the first element matching `selector` with real mouse events (after
    /// scrolling it into view); fails if it is missing, not shown, or covered by another element
    /// (a modal dialog, an overlay) so that a person could not click it.
    pub fn click(&mut self, selector: &str) -> anyhow::Result<()> {
        let point = self.evaluate(&format!(
            "(() => {{
                const e = document.querySelector({sel});
                if (!e) return 'no element matches';
                e.scrollIntoView({{block: 'center', inline: 'center'}});
                const r = e.getBoundingClientRect();
                if (r.width === 0 || r.height === 0) return 'the element is not shown';
                const x = r.left + r.width / 2, y = r.top + r.height / 2;
                const top = document.elementFromPoint(x, y);
                if (!top || !(top === e || e.contains(top)))
                    return 'the element is covered by ' + (top ? top.outerHTML.slice(0, 120) : 'nothing');
                return [x, y];
            }})()",
            sel = js_string(selector)
        ))?;
        let (x, y) = match point.as_array().map(Vec::as_slice) {
            Some([x, y]) => (
                x.as_f64().unwrap_or_default(),
                y.as_f64().unwrap_or_default(),
            ),
            _ => bail!("cannot click {selector}: {}", display_value(&point)),
        };
        for kind in ["mouseMoved", "mousePressed", "mouseReleased"] {
            let mut event = json!({ "type": kind, "x": x, "y": y });
            if kind != "mouseMoved" {
                event["button"] = "left".into();
                event["buttons"] = if kind == "mousePressed" { 1 } else { 0 }.into();
                event["clickCount"] = 1.into();
            }
            self.call("Input.dispatchMouseEvent", event)
                .with_context(|| format!("clicking {selector}"))?;
        }
        Ok(())
    }

    /// Focuses the input or textarea matching `selector`, clears it and types `text` into it as
    /// text input (the page sees `input` events, as from a person typing or pasting).
    pub fn fill(&mut self, selector: &str, text: &str) -> anyhow::Result<()> {
        let found = self.evaluate(&format!(
            "(() => {{
                const e = document.querySelector({sel});
                if (!e) return false;
                e.focus();
                e.value = '';
                e.dispatchEvent(new Event('input', {{bubbles: true}}));
                return document.activeElement === e;
            }})()",
            sel = js_string(selector)
        ))?;
        anyhow::ensure!(
            truthy(&found),
            "cannot type into {selector}: no such element, or it takes no focus"
        );
        self.call("Input.insertText", json!({ "text": text }))
            .with_context(|| format!("typing into {selector}"))?;
        let typed = self.evaluate(&format!(
            "document.querySelector({}).value",
            js_string(selector)
        ))?;
        anyhow::ensure!(
            typed.as_str() == Some(text),
            "typed into {selector} but it holds {typed}"
        );
        Ok(())
    }

    /// Sets the files of the `<input type=file>` matching `selector`, as a person choosing them
    /// would (the page sees `input` and `change` events).
    pub fn set_files(&mut self, selector: &str, files: &[&Path]) -> anyhow::Result<()> {
        let document = self.call("DOM.getDocument", json!({ "depth": 0 }))?;
        let root = document
            .pointer("/root/nodeId")
            .and_then(Value::as_i64)
            .ok_or_else(|| anyhow!("DOM.getDocument answered without a root node: {document}"))?;
        let found = self.call(
            "DOM.querySelector",
            json!({ "nodeId": root, "selector": selector }),
        )?;
        let node = found
            .get("nodeId")
            .and_then(Value::as_i64)
            .filter(|&id| id != 0)
            .ok_or_else(|| anyhow!("no element matches {selector}"))?;
        let files: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
        self.call(
            "DOM.setFileInputFiles",
            json!({ "files": files, "nodeId": node }),
        )
        .with_context(|| format!("setting the files of {selector}"))?;
        Ok(())
    }

    /// The page's cookies as the protocol describes them (`name`, `value`, `httpOnly`,
    /// `sameSite`, …), those the page's scripts cannot read included.
    pub fn cookies(&mut self) -> anyhow::Result<Vec<Value>> {
        let answer = self.call("Network.getCookies", json!({}))?;
        Ok(answer
            .get("cookies")
            .and_then(Value::as_array)
            .cloned()
            .unwrap_or_default())
    }

    /// A PNG screenshot of the page's viewport.
    pub fn screenshot(&mut self) -> anyhow::Result<Vec<u8>> {
        let shot = self.call(
            "Page.captureScreenshot",
            json!({ "format": "png", "fromSurface": true }),
        )?;
        let data = str_at(&shot, "/data", "Page.captureScreenshot")?;
        base64::engine::general_purpose::STANDARD
            .decode(data)
            .context("Page.captureScreenshot answered with data that is not base64")
    }

    /// Takes a screenshot and writes it to `path`; returns its bytes.
    pub fn save_screenshot(&mut self, path: &Path) -> anyhow::Result<Vec<u8>> {
        let png = self.screenshot()?;
        std::fs::write(path, &png).with_context(|| format!("writing {}", path.display()))?;
        Ok(png)
    }

    /// Emulates a viewport of `width × height` CSS pixels at `device_scale_factor` device pixels
    /// per CSS pixel, as a phone (`mobile`: the meta viewport applies, overlay scrollbars) or a
    /// desktop window.
    pub fn set_viewport(
        &mut self,
        width: u32,
        height: u32,
        device_scale_factor: f64,
        mobile: bool,
    ) -> anyhow::Result<()> {
        self.call(
            "Emulation.setDeviceMetricsOverride",
            json!({
                "width": width,
                "height": height,
                "deviceScaleFactor": device_scale_factor,
                "mobile": mobile,
            }),
        )?;
        Ok(())
    }
}

/// A JavaScript function of a selector: whether its first element is laid out with a non-empty
/// box and not hidden by `visibility`.
const VISIBLE_JS: &str = "((sel) => {
    const e = document.querySelector(sel);
    if (!e) return false;
    const r = e.getBoundingClientRect();
    return r.width > 0 && r.height > 0 && getComputedStyle(e).visibility !== 'hidden';
})";

/// `text` as a JavaScript string literal.
pub fn js_string(text: &str) -> String {
    Value::from(text).to_string()
}

/// JavaScript's truthiness of a JSON value.
pub fn truthy(value: &Value) -> bool {
    match value {
        Value::Null => false,
        Value::Bool(b) => *b,
        Value::Number(n) => n.as_f64().is_some_and(|n| n != 0.0 && !n.is_nan()),
        Value::String(s) => !s.is_empty(),
        Value::Array(_) | Value::Object(_) => true,
    }
}

/// A string value without its quotes; anything else as JSON.
fn display_value(value: &Value) -> String {
    value
        .as_str()
        .map_or_else(|| value.to_string(), str::to_string)
}

/// The first line of `expression`, shortened, for error messages.
fn abbreviate(expression: &str) -> String {
    let flat: String = expression.split_whitespace().collect::<Vec<_>>().join(" ");
    match flat.char_indices().nth(160) {
        Some((cut, _)) => format!("{}…", &flat[..cut]),
        None => flat,
    }
}

/// The string at `pointer` in the answer to `method`.
fn str_at(answer: &Value, pointer: &str, method: &str) -> anyhow::Result<String> {
    answer
        .pointer(pointer)
        .and_then(Value::as_str)
        .map(str::to_string)
        .ok_or_else(|| anyhow!("{method} answered without {pointer}: {answer}"))
}

/// Opens the WebSocket of a `ws://HOST:PORT/…` DevTools address.
fn connect(url: &str) -> anyhow::Result<WebSocket<TcpStream>> {
    let authority = url
        .strip_prefix("ws://")
        .and_then(|rest| rest.split('/').next())
        .ok_or_else(|| anyhow!("not a ws:// address"))?;
    let stream =
        TcpStream::connect(authority).with_context(|| format!("connecting to {authority}"))?;
    stream.set_read_timeout(Some(COMMAND_TIMEOUT))?;
    stream.set_nodelay(true)?;
    let (socket, _response) =
        tungstenite::client(url, stream).map_err(|e| anyhow!("WebSocket handshake: {e}"))?;
    Ok(socket)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A `data:` URL of an HTML page.
    fn page(html: &str) -> String {
        let encoded = base64::engine::general_purpose::STANDARD.encode(html);
        format!("data:text/html;base64,{encoded}")
    }

    #[test]
    fn evaluate_returns_values_awaits_promises_and_names_exceptions() {
        let mut b = match Browser::launch_for(
            "evaluate_returns_values_awaits_promises_and_names_exceptions",
        ) {
            Some(b) => b,
            None => return,
        };
        assert_eq!(b.evaluate("1 + 1").unwrap(), json!(2));
        assert_eq!(
            b.evaluate("({a: [1, 'x'], b: null})").unwrap(),
            json!({"a": [1, "x"], "b": null})
        );
        assert_eq!(b.evaluate("undefined").unwrap(), Value::Null);
        assert_eq!(
            b.evaluate("new Promise(r => setTimeout(() => r('later'), 50))")
                .unwrap(),
            json!("later")
        );
        let e = b
            .evaluate("(() => { throw new TypeError('no such thing') })()")
            .unwrap_err()
            .to_string();
        assert!(e.contains("TypeError: no such thing"), "{e}");
        let e = b
            .evaluate("Promise.reject(new Error('refused'))")
            .unwrap_err();
        assert!(e.to_string().contains("refused"), "{e}");
    }

    #[test]
    fn a_page_is_typed_into_clicked_and_waited_for() {
        let mut b = match Browser::launch_for("a_page_is_typed_into_clicked_and_waited_for") {
            Some(b) => b,
            None => return,
        };
        b.navigate(&page(
            "<!doctype html><title>t</title>
             <input id=name><textarea id=text></textarea>
             <input id=files type=file multiple>
             <button id=go onclick=\"document.getElementById('out').textContent =
                 document.getElementById('name').value + '|' + document.getElementById('text').value;
                 setTimeout(() => document.getElementById('late').hidden = false, 200)\">go</button>
             <p id=out></p><p id=late hidden>late</p>
             <div id=cover style='position:fixed;inset:0' hidden></div>",
        ))
        .unwrap();
        assert_eq!(b.evaluate("document.title").unwrap(), json!("t"));
        b.fill("#name", "alice").unwrap();
        b.fill("#text", "line one\nline \"two\"").unwrap();
        assert!(!b.is_visible("#late").unwrap());
        b.click("#go").unwrap();
        assert_eq!(
            b.evaluate("document.getElementById('out').textContent")
                .unwrap(),
            json!("alice|line one\nline \"two\"")
        );
        b.wait_visible("#late", Duration::from_secs(5)).unwrap();

        // A file chosen for a file input reaches the page with its contents.
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("tree.obj");
        std::fs::write(&file, "v 0 0 0\n").unwrap();
        b.set_files("#files", &[&file]).unwrap();
        assert_eq!(
            b.evaluate("document.getElementById('files').files[0].text()")
                .unwrap(),
            json!("v 0 0 0\n")
        );

        // What cannot be clicked or found says so.
        let e = b.click("#missing").unwrap_err().to_string();
        assert!(e.contains("#missing") && e.contains("no element"), "{e}");
        b.evaluate("document.getElementById('cover').hidden = false")
            .unwrap();
        let e = b.click("#go").unwrap_err().to_string();
        assert!(e.contains("covered by") && e.contains("cover"), "{e}");
        let e = b
            .wait_until(
                "the answer to appear",
                "document.body.dataset.answer",
                Duration::from_millis(300),
            )
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("waiting for the answer to appear") && e.contains("dataset.answer"),
            "{e}"
        );
    }

    #[test]
    fn screenshots_are_pngs_of_the_viewport_desktop_or_phone() {
        let mut b =
            match Browser::launch_for("screenshots_are_pngs_of_the_viewport_desktop_or_phone") {
                Some(b) => b,
                None => return,
            };
        b.navigate(&page(
            "<!doctype html><meta name=viewport content='width=device-width'>
             <body style='margin:0;background:rgb(200,30,40)'>",
        ))
        .unwrap();
        let size = |png: &[u8]| {
            assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
            let be = |at: usize| u32::from_be_bytes(png[at..at + 4].try_into().unwrap());
            (be(16), be(20))
        };
        assert_eq!(size(&b.screenshot().unwrap()), DESKTOP_VIEWPORT);
        b.set_viewport(390, 844, 2.0, true).unwrap();
        assert_eq!(b.evaluate("innerWidth").unwrap(), json!(390));
        assert_eq!(size(&b.screenshot().unwrap()), (780, 1688));
    }

    #[test]
    fn dropping_the_browser_ends_its_processes() {
        let b = match Browser::launch_for("dropping_the_browser_ends_its_processes") {
            Some(b) => b,
            None => return,
        };
        let pid = b.pid();
        let profile = b.process._profile.path().display().to_string();
        assert!(Path::new(&format!("/proc/{pid}")).exists());
        drop(b);
        // Every process that ran with this profile is gone within a few seconds.
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let left: Vec<String> = std::fs::read_dir("/proc")
                .unwrap()
                .filter_map(|e| e.ok())
                .filter_map(|e| std::fs::read(e.path().join("cmdline")).ok())
                .map(|c| String::from_utf8_lossy(&c).replace('\0', " "))
                .filter(|c| c.contains(&profile))
                .collect();
            if left.is_empty() {
                break;
            }
            assert!(Instant::now() < deadline, "still running: {left:?}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}
