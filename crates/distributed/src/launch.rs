//! The launch environment, as torchrun sets it (and SLURM scripts export it): `RANK` (this
//! process's rank in the group), `WORLD_SIZE` (the number of processes), `LOCAL_RANK` (its rank
//! on this machine), `MASTER_ADDR` / `MASTER_PORT` (where rank 0 serves the TCPStore rendezvous).
use std::net::TcpListener;

use crate::DistError;

/// A validated launch environment.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LaunchEnv {
    pub rank: usize,
    pub world_size: usize,
    pub local_rank: usize,
    /// The ranks on this machine (`LOCAL_WORLD_SIZE`; the whole world when unset).
    pub local_world_size: usize,
    pub master_addr: String,
    pub master_port: u16,
}

impl LaunchEnv {
    /// Reads the process environment: `None` when `WORLD_SIZE` is unset (a single-process run),
    /// an error naming the variable when one is missing or malformed.
    pub fn from_env() -> Result<Option<Self>, DistError> {
        Self::from_lookup(|k| std::env::var(k).ok())
    }

    /// [`LaunchEnv::from_env`] over any lookup (tests).
    pub fn from_lookup(get: impl Fn(&str) -> Option<String>) -> Result<Option<Self>, DistError> {
        let Some(world) = get("WORLD_SIZE") else { return Ok(None) };
        let number = |name: &'static str, v: &str| -> Result<usize, DistError> {
            v.trim().parse::<usize>().map_err(|_| DistError::Env { name, problem: format!("'{v}' is not a non-negative integer") })
        };
        let required = |name: &'static str| get(name).ok_or(DistError::Env { name, problem: "is not set (WORLD_SIZE is, so this is a distributed launch)".into() });
        let world_size = number("WORLD_SIZE", &world)?;
        if world_size == 0 {
            return Err(DistError::Env { name: "WORLD_SIZE", problem: "must be at least 1".into() });
        }
        let rank = number("RANK", &required("RANK")?)?;
        if rank >= world_size {
            return Err(DistError::Env { name: "RANK", problem: format!("{rank} is not below WORLD_SIZE {world_size}") });
        }
        let local_rank = match get("LOCAL_RANK") {
            Some(v) => number("LOCAL_RANK", &v)?,
            None => rank,
        };
        let local_world_size = match get("LOCAL_WORLD_SIZE") {
            Some(v) => number("LOCAL_WORLD_SIZE", &v)?.max(1),
            None => world_size,
        };
        if local_rank >= local_world_size {
            return Err(DistError::Env { name: "LOCAL_RANK", problem: format!("{local_rank} is not below LOCAL_WORLD_SIZE {local_world_size}") });
        }
        let master_addr = get("MASTER_ADDR").unwrap_or_else(|| "127.0.0.1".into());
        if master_addr.trim().is_empty() {
            return Err(DistError::Env { name: "MASTER_ADDR", problem: "is empty".into() });
        }
        let port = required("MASTER_PORT")?;
        let master_port = port
            .trim()
            .parse::<u16>()
            .ok()
            .filter(|&p| p > 0)
            .ok_or_else(|| DistError::Env { name: "MASTER_PORT", problem: format!("'{port}' is not a port number (1-65535)") })?;
        Ok(Some(Self { rank, world_size, local_rank, local_world_size, master_addr, master_port }))
    }

    /// Whether the rendezvous address is this machine's loopback.
    pub fn is_loopback(&self) -> bool {
        let a = self.master_addr.trim();
        a == "localhost" || a == "::1" || a.starts_with("127.")
    }

    /// The variables a child process of a local launch gets.
    pub fn to_vars(&self) -> Vec<(&'static str, String)> {
        vec![
            ("RANK", self.rank.to_string()),
            ("WORLD_SIZE", self.world_size.to_string()),
            ("LOCAL_RANK", self.local_rank.to_string()),
            ("LOCAL_WORLD_SIZE", self.local_world_size.to_string()),
            ("MASTER_ADDR", self.master_addr.clone()),
            ("MASTER_PORT", self.master_port.to_string()),
        ]
    }
}

/// A port on 127.0.0.1 that was free a moment ago (the OS's choice), for a local launch.
pub fn free_loopback_port() -> std::io::Result<u16> {
    Ok(TcpListener::bind(("127.0.0.1", 0))?.local_addr()?.port())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(pairs: &[(&str, &str)]) -> Result<Option<LaunchEnv>, DistError> {
        let m: HashMap<String, String> = pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        LaunchEnv::from_lookup(|k| m.get(k).cloned())
    }

    #[test]
    fn reads_torchruns_variables_and_names_the_bad_one() {
        assert_eq!(env(&[]).unwrap(), None);
        let e = env(&[("WORLD_SIZE", "2"), ("RANK", "1"), ("MASTER_ADDR", "10.0.0.2"), ("MASTER_PORT", "29500"), ("LOCAL_RANK", "0")]).unwrap().unwrap();
        assert_eq!((e.rank, e.world_size, e.local_rank, e.local_world_size, e.master_port), (1, 2, 0, 2, 29500));
        assert!(!e.is_loopback());
        let roundtrip: HashMap<String, String> = e.to_vars().into_iter().map(|(k, v)| (k.to_string(), v)).collect();
        assert_eq!(LaunchEnv::from_lookup(|k| roundtrip.get(k).cloned()).unwrap().unwrap(), e);
        let msg = |r: Result<Option<LaunchEnv>, DistError>| r.unwrap_err().to_string();
        assert!(msg(env(&[("WORLD_SIZE", "2"), ("MASTER_PORT", "1")])).contains("RANK: is not set"));
        assert!(msg(env(&[("WORLD_SIZE", "2"), ("RANK", "2"), ("MASTER_PORT", "1")])).contains("not below WORLD_SIZE"));
        assert!(msg(env(&[("WORLD_SIZE", "x"), ("RANK", "0"), ("MASTER_PORT", "1")])).contains("WORLD_SIZE"));
        assert!(msg(env(&[("WORLD_SIZE", "0")])).contains("at least 1"));
        assert!(msg(env(&[("WORLD_SIZE", "2"), ("RANK", "0"), ("MASTER_PORT", "70000")])).contains("MASTER_PORT"));
        assert!(msg(env(&[("WORLD_SIZE", "2"), ("RANK", "0")])).contains("MASTER_PORT: is not set"));
        // LOCAL_RANK and MASTER_ADDR default as torchrun's single-node launch sets them.
        let d = env(&[("WORLD_SIZE", "1"), ("RANK", "0"), ("MASTER_PORT", "29500")]).unwrap().unwrap();
        assert_eq!((d.local_rank, d.master_addr.as_str(), d.is_loopback()), (0, "127.0.0.1", true));
    }
}
