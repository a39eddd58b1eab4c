//! Network namespaces standing for hosts, for the two-host tests (`tests/two_hosts.rs`) and
//! `bench link` (`benches/link.rs`): a learner namespace and actor namespaces, each actor
//! namespace joined to the learner's by a veth pair of its own, and nothing else, so that no
//! traffic leaves them. Made as root, removed when dropped.

use std::path::Path;
use std::process::Command;

/// Runs `ip args`; its error output on failure.
pub(crate) fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// Whether this process runs as root (uid 0), read from /proc.
pub(crate) fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status").is_ok_and(|s| {
        s.lines()
            .find(|l| l.starts_with("Uid:"))
            .and_then(|l| l.split_whitespace().nth(1))
            == Some("0")
    })
}

/// The learner namespace's address on actor host `h`'s subnet `10.<net>.<h>.0/24` (the host's
/// own end is `.2`).
pub(crate) fn learner_address(net: u8, h: usize) -> String {
    format!("10.{net}.{h}.1")
}

/// Namespace 0 (the learner host) and namespaces `1..=actor_hosts`, named by a two-letter tag and
/// an id (a process id), so that tests running at once make namespaces of their own.
pub(crate) struct Namespaces {
    pub(crate) names: Vec<String>,
    tag: String,
    id: u32,
    /// Whether dropping removes them (the process that made them).
    owned: bool,
}

impl Namespaces {
    /// The names of namespaces another process made (`make` with the same arguments).
    pub(crate) fn named(tag: &str, id: u32, actor_hosts: usize) -> Self {
        Self {
            names: (0..=actor_hosts)
                .map(|h| format!("c{tag}{h}n{id}"))
                .collect(),
            tag: tag.into(),
            id,
            owned: false,
        }
    }

    /// Makes them, actor host `h`'s pair on `10.<net>.<h>.0/24`; `Err` with `ip`'s reason where
    /// they cannot be made.
    pub(crate) fn make(tag: &str, id: u32, actor_hosts: usize, net: u8) -> Result<Self, String> {
        let mut made = Self::named(tag, id, actor_hosts);
        made.owned = true;
        for n in &made.names {
            ip(&["netns", "add", n])?;
        }
        for h in 1..=actor_hosts {
            let (l_dev, a_dev) = (made.veth(h, 'l'), made.veth(h, 'a'));
            ip(&[
                "link", "add", &l_dev, "type", "veth", "peer", "name", &a_dev,
            ])?;
            for (ns, dev, end) in [(0, &l_dev, 1), (h, &a_dev, 2)] {
                let ns = &made.names[ns];
                ip(&["link", "set", dev, "netns", ns])?;
                let address = format!("10.{net}.{h}.{end}/24");
                ip(&["-n", ns, "addr", "add", &address, "dev", dev])?;
                ip(&["-n", ns, "link", "set", dev, "up"])?;
                ip(&["-n", ns, "link", "set", "lo", "up"])?;
            }
        }
        Ok(made)
    }

    /// The end in namespace `h` (side `'l'`: the learner's end of the pair) of actor host `h`'s
    /// veth pair.
    fn veth(&self, h: usize, side: char) -> String {
        format!("cv{}{h}{side}{}", self.tag, self.id)
    }

    /// `program` to be run in namespace `ns`.
    pub(crate) fn command(&self, ns: usize, program: &Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.names[ns]]).arg(program);
        c
    }

    /// Brings actor host `h`'s end of its veth pair down or up.
    #[allow(
        dead_code,
        reason = "the link-cut test uses it; bench link, which shares this module, does not"
    )]
    pub(crate) fn set_link(&self, h: usize, up: bool) -> Result<(), String> {
        let state = if up { "up" } else { "down" };
        ip(&[
            "-n",
            &self.names[h],
            "link",
            "set",
            &self.veth(h, 'a'),
            state,
        ])
    }
}

impl Drop for Namespaces {
    fn drop(&mut self) {
        // Deleting a namespace deletes the veth end inside it, and with it the pair.
        if self.owned {
            for n in &self.names {
                let _ = ip(&["netns", "del", n]);
            }
        }
    }
}
