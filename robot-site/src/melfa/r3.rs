//! The R3 text protocol on TCP 10001 (docs/reference/melfa.md §1.1, §4): a small subset used to
//! read the controller's error and to reset it and restart the Mxt program without the pendant.
//!
//! Owns: the request/reply text format of the simulator's R3 port ([`respond`], pure) and a
//! blocking client ([`R3Client`]) for the driver and tools. Must never be called on the
//! per-cycle path: it blocks on TCP.
//!
//! Requests are `<robot>;<slot>;<COMMAND>` ended by CR (LF accepted), e.g. `1;1;STATE`.
//! Replies start with `QoK` (done) or `QeR` (refused). The simulator's reply payloads are our own
//! format — the real controller's exact STATE/ERRORMES layouts are not in the reference:
//! - `STATE` → `QoKPROG=<RUN|END|ALARM|STOP>;ERR=<code>`
//! - `ERRORMES` → `QoK<code>;<message>` (`QoK0;no error` when clear)
//! - `RSTALRM` → `QoK`; `RUN[<name>…]` → `QoK`, or `QeR<code>` while an alarm is active;
//!   `STOP` → `QoK`; `CNTLON`/`CNTLOFF`/`SRVON`/`SRVOFF` → `QoK` (accepted, no effect).

use crate::melfa::Alarm;
use crate::melfa::sim::{ProgramState, SimCore};
use std::io::{self, BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;
use thiserror::Error;

/// Longest accepted request or reply line (bytes).
pub const MAX_LINE: usize = 512;

/// Answer one request line against a simulator core. Pure apart from mutating `core`.
pub fn respond(core: &mut SimCore, line: &str) -> String {
    let line = line.trim();
    let mut parts = line.splitn(3, ';');
    let (Some(_robot), Some(_slot), Some(cmd)) = (parts.next(), parts.next(), parts.next()) else {
        return format!("QeR0000;malformed request `{line}` (expected <robot>;<slot>;<COMMAND>)");
    };
    let upper = cmd.trim().to_ascii_uppercase();
    let alarm_code = core.alarm().map_or(0, |a| a.code);
    if upper == "STATE" {
        let prog = match core.state() {
            ProgramState::Running => "RUN",
            ProgramState::Ended => "END",
            ProgramState::Alarm => "ALARM",
            ProgramState::Stopped => "STOP",
        };
        format!("QoKPROG={prog};ERR={alarm_code}")
    } else if upper.starts_with("ERRORMES") {
        match core.alarm() {
            Some(a) => format!("QoK{};{}", a.code, a.message),
            None => "QoK0;no error".to_owned(),
        }
    } else if upper == "RSTALRM" {
        core.reset_alarm();
        "QoK".to_owned()
    } else if upper.starts_with("RUN") {
        if core.restart() {
            "QoK".to_owned()
        } else {
            format!("QeR{alarm_code}")
        }
    } else if upper == "STOP" {
        core.stop_program();
        "QoK".to_owned()
    } else if matches!(upper.as_str(), "CNTLON" | "CNTLOFF" | "SRVON" | "SRVOFF") {
        "QoK".to_owned()
    } else {
        format!("QeR0000;unknown command `{}`", cmd.trim())
    }
}

/// Errors of the R3 client.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum R3Error {
    /// TCP connect/read/write failed or timed out.
    #[error("R3 link to {addr}: {source}")]
    Io {
        /// Controller address.
        addr: SocketAddr,
        /// OS error.
        #[source]
        source: io::Error,
    },
    /// The controller refused the request (`QeR…`).
    #[error("R3 request `{request}` refused: {reply}")]
    Refused {
        /// The request sent.
        request: String,
        /// The reply line.
        reply: String,
    },
    /// The reply was not understood.
    #[error("R3 reply to `{request}` not understood: {reply}")]
    Protocol {
        /// The request sent.
        request: String,
        /// The reply line.
        reply: String,
    },
}

/// A blocking R3 client (one TCP connection).
#[derive(Debug)]
pub struct R3Client {
    addr: SocketAddr,
    reader: BufReader<TcpStream>,
}

impl R3Client {
    /// Connect with `timeout` for the connection and for every later read/write.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<R3Client, R3Error> {
        let io = |source| R3Error::Io { addr, source };
        let stream = TcpStream::connect_timeout(&addr, timeout).map_err(io)?;
        stream.set_read_timeout(Some(timeout)).map_err(io)?;
        stream.set_write_timeout(Some(timeout)).map_err(io)?;
        stream.set_nodelay(true).map_err(io)?;
        Ok(R3Client {
            addr,
            reader: BufReader::new(stream),
        })
    }

    /// Send `1;1;<command>` and return the reply line (without terminator). `QeR` replies are
    /// returned as [`R3Error::Refused`].
    pub fn request(&mut self, command: &str) -> Result<String, R3Error> {
        let addr = self.addr;
        let io = |source| R3Error::Io { addr, source };
        let line = format!("1;1;{command}\r");
        self.reader
            .get_mut()
            .write_all(line.as_bytes())
            .map_err(io)?;
        let mut buf = Vec::new();
        // Replies end with CR (LF tolerated).
        loop {
            let chunk = self.reader.fill_buf().map_err(io)?;
            if chunk.is_empty() {
                return Err(io(io::Error::new(
                    io::ErrorKind::UnexpectedEof,
                    "connection closed",
                )));
            }
            if let Some(pos) = chunk.iter().position(|&b| b == b'\r' || b == b'\n') {
                buf.extend_from_slice(&chunk[..pos]);
                self.reader.consume(pos + 1);
                break;
            }
            let n = chunk.len();
            buf.extend_from_slice(chunk);
            self.reader.consume(n);
            if buf.len() > MAX_LINE {
                break;
            }
        }
        let reply = String::from_utf8_lossy(&buf).trim().to_owned();
        if reply.starts_with("QoK") {
            Ok(reply)
        } else if reply.starts_with("QeR") {
            Err(R3Error::Refused {
                request: command.to_owned(),
                reply,
            })
        } else {
            Err(R3Error::Protocol {
                request: command.to_owned(),
                reply,
            })
        }
    }

    /// The controller's current error, via `ERRORMES`; `None` when clear.
    pub fn alarm(&mut self) -> Result<Option<Alarm>, R3Error> {
        let reply = self.request("ERRORMES")?;
        let body = &reply[3..];
        let (code, message) = body.split_once(';').unwrap_or((body, ""));
        let code: u32 = code.trim().parse().map_err(|_| R3Error::Protocol {
            request: "ERRORMES".to_owned(),
            reply: reply.clone(),
        })?;
        Ok((code != 0).then(|| Alarm {
            code,
            message: message.to_owned(),
        }))
    }

    /// Reset the alarm and restart the Mxt program: `RSTALRM`, then `RUN<program>;1`.
    pub fn reset_and_run(&mut self, program: &str) -> Result<(), R3Error> {
        self.request("RSTALRM")?;
        self.request(&format!("RUN{program};1"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    //! The text protocol against a pure core.
    use super::*;
    use crate::melfa::sim::{SimConfig, codes};

    #[test]
    fn state_errormes_reset_and_run() {
        let mut core = SimCore::new(SimConfig::default()).unwrap();
        core.tick(0);
        assert_eq!(respond(&mut core, "1;1;STATE\r"), "QoKPROG=RUN;ERR=0");
        assert_eq!(respond(&mut core, "1;1;ERRORMES"), "QoK0;no error");
        core.inject_alarm(codes::INJECTED, "boom");
        assert_eq!(
            respond(&mut core, "1;1;STATE"),
            format!("QoKPROG=ALARM;ERR={}", codes::INJECTED)
        );
        assert_eq!(
            respond(&mut core, "1;1;ERRORMES"),
            format!("QoK{};boom", codes::INJECTED)
        );
        assert!(respond(&mut core, "1;1;RUNTELEOP;1").starts_with("QeR"));
        assert_eq!(respond(&mut core, "1;1;RSTALRM"), "QoK");
        assert_eq!(respond(&mut core, "1;1;STATE"), "QoKPROG=STOP;ERR=0");
        assert_eq!(respond(&mut core, "1;1;RUNTELEOP;1"), "QoK");
        assert_eq!(core.state(), ProgramState::Running);
        assert!(respond(&mut core, "garbage").starts_with("QeR"));
        assert!(respond(&mut core, "1;1;FLY").starts_with("QeR"));
    }
}
