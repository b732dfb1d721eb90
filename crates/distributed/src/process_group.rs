//! [`ProcessGroup`]: one c10d process group (a TCPStore rendezvous and a Gloo or NCCL backend),
//! with the collectives data-parallel training uses.
//!
//! Gradients are averaged in flat buckets of at most [`BUCKET_BYTES`] (DDP's default
//! `bucket_cap_mb = 25`): the tensors of a bucket are concatenated, summed across ranks in one
//! all-reduce, divided by the world size and copied back; all buckets are in flight at once.
use std::ffi::{c_char, c_int, c_void, CStr, CString};
use std::time::Duration;

use tch::{Kind, Tensor};
use torch_sys::C_tensor;

use crate::{DistError, LaunchEnv};

/// DDP's default bucket size, 25 MiB.
pub const BUCKET_BYTES: usize = 25 * 1024 * 1024;

/// The default time a rendezvous or a collective may take before it fails (PyTorch's is 30
/// minutes; a stopped peer should be reported sooner). `DIFFPOLICY_DIST_TIMEOUT_S` overrides it.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(300);

extern "C" {
    #[allow(clippy::too_many_arguments)]
    fn dp_c10d_new(backend: *const c_char, addr: *const c_char, loopback: c_int, port: c_int, rank: c_int, world: c_int, timeout_ms: i64, err: *mut *mut c_char) -> *mut c_void;
    fn dp_c10d_free(g: *mut c_void);
    fn dp_c10d_free_message(s: *mut c_char);
    fn dp_c10d_all_reduce_sum(g: *mut c_void, ts: *const *mut C_tensor, n: usize, err: *mut *mut c_char) -> c_int;
    fn dp_c10d_broadcast(g: *mut c_void, ts: *const *mut C_tensor, n: usize, root: c_int, err: *mut *mut c_char) -> c_int;
    fn dp_c10d_barrier(g: *mut c_void, err: *mut *mut c_char) -> c_int;
}

/// Which c10d backend runs the collectives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// `ProcessGroupGloo`: CPU tensors, TCP.
    Gloo,
    /// `ProcessGroupNCCL`: CUDA tensors (a build with `DIFFPOLICY_CUDA=1`).
    Nccl,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::Gloo => "gloo",
            Backend::Nccl => "nccl",
        }
    }
}

/// A c10d process group of `world` ranks; this process is `rank`.
pub struct ProcessGroup {
    raw: *mut c_void,
    rank: usize,
    world: usize,
    backend: Backend,
}

// c10d's backends may be called from any thread (torch.distributed does); a handle is used by
// one thread at a time (`&mut`-free calls are still serialized by the caller holding it).
unsafe impl Send for ProcessGroup {}

/// The timeout from `DIFFPOLICY_DIST_TIMEOUT_S`, else [`DEFAULT_TIMEOUT`].
pub fn timeout_from_env() -> Result<Duration, DistError> {
    match std::env::var("DIFFPOLICY_DIST_TIMEOUT_S") {
        Err(_) => Ok(DEFAULT_TIMEOUT),
        Ok(v) => v
            .trim()
            .parse::<f64>()
            .ok()
            .filter(|s| s.is_finite() && *s > 0.0 && *s < 1e7)
            .map(Duration::from_secs_f64)
            .ok_or(DistError::Env { name: "DIFFPOLICY_DIST_TIMEOUT_S", problem: format!("'{v}' is not a positive number of seconds") }),
    }
}

impl ProcessGroup {
    /// Joins the group: rank 0 serves the TCPStore at `MASTER_ADDR:MASTER_PORT`, the others
    /// connect, and the backend connects every pair. Fails when not every rank arrives within
    /// `timeout`, which also bounds every later collective.
    pub fn new(env: &LaunchEnv, backend: Backend, timeout: Duration) -> Result<Self, DistError> {
        let name = CString::new(backend.name()).expect("no NUL in a backend name");
        let addr = CString::new(env.master_addr.trim()).map_err(|_| DistError::Env { name: "MASTER_ADDR", problem: "holds a NUL byte".into() })?;
        let mut err: *mut c_char = std::ptr::null_mut();
        let ms = i64::try_from(timeout.as_millis()).unwrap_or(i64::MAX).max(1);
        // SAFETY: the strings outlive the call; `err` is written only on failure.
        let raw = unsafe {
            dp_c10d_new(
                name.as_ptr(),
                addr.as_ptr(),
                c_int::from(env.is_loopback()),
                c_int::from(env.master_port),
                env.rank as c_int,
                env.world_size as c_int,
                ms,
                &mut err,
            )
        };
        if raw.is_null() {
            return Err(DistError::C10d { call: "rendezvous", rank: env.rank, world: env.world_size, message: take_message(err) });
        }
        Ok(Self { raw, rank: env.rank, world: env.world_size, backend })
    }

    pub fn rank(&self) -> usize {
        self.rank
    }

    pub fn world_size(&self) -> usize {
        self.world
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// Waits until every rank has called it.
    pub fn barrier(&self) -> Result<(), DistError> {
        let mut err = std::ptr::null_mut();
        // SAFETY: `raw` is a live group.
        let rc = unsafe { dp_c10d_barrier(self.raw, &mut err) };
        self.check("barrier", rc, err)
    }

    /// Sums each tensor across ranks, in place, one collective per tensor. The tensors must be
    /// contiguous and the same shape on every rank.
    pub fn all_reduce_sum(&self, tensors: &[Tensor]) -> Result<(), DistError> {
        let ptrs = contiguous_ptrs(tensors)?;
        let mut err = std::ptr::null_mut();
        // SAFETY: the pointers are tch's `at::Tensor*` handles, alive for the call.
        let rc = unsafe { dp_c10d_all_reduce_sum(self.raw, ptrs.as_ptr(), ptrs.len(), &mut err) };
        self.check("all_reduce", rc, err)
    }

    /// Copies rank `root`'s values of each tensor into every rank's, in place.
    pub fn broadcast(&self, tensors: &[Tensor], root: usize) -> Result<(), DistError> {
        let ptrs = contiguous_ptrs(tensors)?;
        let mut err = std::ptr::null_mut();
        // SAFETY: as in `all_reduce_sum`.
        let rc = unsafe { dp_c10d_broadcast(self.raw, ptrs.as_ptr(), ptrs.len(), root as c_int, &mut err) };
        self.check("broadcast", rc, err)
    }

    /// Averages the tensors across ranks, in place (DDP's gradient averaging): flat buckets of
    /// at most [`BUCKET_BYTES`], per kind and device, summed and divided by the world size.
    pub fn all_reduce_mean(&self, tensors: &[Tensor]) -> Result<(), DistError> {
        if self.world == 1 {
            return Ok(());
        }
        let world = self.world as f64;
        self.bucketed(tensors, |flats| {
            self.all_reduce_sum(flats)?;
            for f in flats {
                let _ = f.shallow_clone().f_div_scalar_(world)?;
            }
            Ok(())
        })
    }

    /// Copies rank `root`'s values into every rank's tensors, in flat buckets (the initial
    /// weights, as DDP's constructor does).
    pub fn broadcast_bucketed(&self, tensors: &[Tensor], root: usize) -> Result<(), DistError> {
        if self.world == 1 {
            return Ok(());
        }
        self.bucketed(tensors, |flats| self.broadcast(flats, root))
    }

    /// Flattens `tensors` into buckets, runs `op` on all of them, copies the results back.
    fn bucketed(&self, tensors: &[Tensor], op: impl FnOnce(&[Tensor]) -> Result<(), DistError>) -> Result<(), DistError> {
        let _guard = tch::no_grad_guard();
        let buckets = plan_buckets(tensors, BUCKET_BYTES);
        let flats = buckets
            .iter()
            .map(|b| {
                let parts: Vec<Tensor> = b.iter().map(|&i| tensors[i].detach().f_reshape([-1])).collect::<Result<_, _>>()?;
                Tensor::f_cat(&parts, 0)
            })
            .collect::<Result<Vec<_>, _>>()?;
        op(&flats)?;
        for (b, flat) in buckets.iter().zip(&flats) {
            let mut offset = 0i64;
            for &i in b {
                let t = &tensors[i];
                let n = t.numel() as i64;
                let mut dst = t.detach();
                dst.f_copy_(&flat.f_narrow(0, offset, n)?.f_view(t.size().as_slice())?)?;
                offset += n;
            }
        }
        Ok(())
    }

    fn check(&self, call: &'static str, rc: c_int, err: *mut c_char) -> Result<(), DistError> {
        if rc == 0 {
            return Ok(());
        }
        Err(DistError::C10d { call, rank: self.rank, world: self.world, message: take_message(err) })
    }
}

impl Drop for ProcessGroup {
    fn drop(&mut self) {
        // SAFETY: `raw` came from dp_c10d_new and is freed once.
        unsafe { dp_c10d_free(self.raw) }
    }
}

/// Groups tensor indices into buckets of one kind and device, each at most `cap` bytes (a
/// larger tensor is a bucket of its own), in order.
fn plan_buckets(tensors: &[Tensor], cap: usize) -> Vec<Vec<usize>> {
    let mut open: Vec<((Kind, tch::Device), Vec<usize>, usize)> = Vec::new();
    let mut done = Vec::new();
    for (i, t) in tensors.iter().enumerate() {
        let key = (t.kind(), t.device());
        let bytes = t.numel() * t.kind().elt_size_in_bytes();
        match open.iter_mut().position(|(k, _, _)| *k == key) {
            Some(j) if open[j].2 + bytes <= cap => {
                open[j].1.push(i);
                open[j].2 += bytes;
            }
            Some(j) => {
                let (_, full, _) = std::mem::replace(&mut open[j], (key, vec![i], bytes));
                done.push(full);
            }
            None => open.push((key, vec![i], bytes)),
        }
    }
    done.extend(open.into_iter().map(|(_, b, _)| b));
    done
}

fn contiguous_ptrs(tensors: &[Tensor]) -> Result<Vec<*mut C_tensor>, DistError> {
    tensors
        .iter()
        .enumerate()
        .map(|(i, t)| {
            if t.is_contiguous() {
                Ok(t.as_ptr() as *mut C_tensor)
            } else {
                Err(DistError::Tensor(format!("tensor {i} of a collective is not contiguous (size {:?})", t.size())))
            }
        })
        .collect()
}

fn take_message(err: *mut c_char) -> String {
    if err.is_null() {
        return "no message".into();
    }
    // SAFETY: the shim wrote a NUL-terminated malloc'd string; we free it once.
    let s = unsafe { CStr::from_ptr(err) }.to_string_lossy().into_owned();
    unsafe { dp_c10d_free_message(err) };
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_respect_the_cap_and_keep_kinds_apart() {
        let f = |n: i64| Tensor::zeros([n], (Kind::Float, tch::Device::Cpu));
        let d = |n: i64| Tensor::zeros([n], (Kind::Double, tch::Device::Cpu));
        let ts = [f(10), f(10), d(3), f(10), f(30)];
        // 80-byte buckets: floats 0 and 1 fill one, 3 starts the next, 4 (120 bytes) is alone;
        // the double tensor has a bucket of its own.
        assert_eq!(plan_buckets(&ts, 80), vec![vec![0, 1], vec![3], vec![4], vec![2]]);
        assert_eq!(plan_buckets(&ts, 1 << 20), vec![vec![0, 1, 3, 4], vec![2]]);
    }

    /// Two ranks in two threads of this process, over loopback Gloo: sums, means (bucketed,
    /// across several buckets), broadcast and barrier give the collective answers.
    #[test]
    fn two_ranks_on_loopback_reduce_and_broadcast() {
        let port = crate::free_loopback_port().unwrap();
        let run = move |rank: usize| {
            let env = LaunchEnv { rank, world_size: 2, local_rank: rank, local_world_size: 2, master_addr: "127.0.0.1".into(), master_port: port };
            let pg = ProcessGroup::new(&env, Backend::Gloo, Duration::from_secs(60)).unwrap();
            let r = rank as f64;
            let a = Tensor::from_slice(&[1.0f32 + r as f32, 2.0, 3.0]);
            pg.all_reduce_sum(&[a.shallow_clone()]).unwrap();
            let b = Tensor::from_slice(&[r, 10.0 * r]).view([2, 1]);
            let c = Tensor::from_slice(&[4.0f32 * r as f32; 5]);
            // A cap of 8 bytes forces a bucket per tensor; the public call uses 25 MiB.
            let ts = [b.shallow_clone(), c.shallow_clone()];
            pg.bucketed(&ts, |flats| {
                pg.all_reduce_sum(flats)?;
                Ok(())
            })
            .unwrap();
            pg.all_reduce_mean(&ts).unwrap();
            let w = Tensor::from_slice(&[r as f32 + 7.0, -1.0]);
            pg.broadcast_bucketed(&[w.shallow_clone()], 1).unwrap();
            pg.barrier().unwrap();
            (Vec::<f32>::try_from(&a).unwrap(), Vec::<f64>::try_from(&b.view([-1])).unwrap(), Vec::<f32>::try_from(&c).unwrap(), Vec::<f32>::try_from(&w).unwrap())
        };
        let h = std::thread::spawn(move || run(1));
        let r0 = run(0);
        let r1 = h.join().unwrap();
        assert_eq!(r0, r1);
        assert_eq!(r0.0, vec![3.0, 4.0, 6.0]);
        // Summed (0 + 1, 0 + 10), then averaged: unchanged, as every rank holds the sum.
        assert_eq!(r0.1, vec![1.0, 10.0]);
        assert_eq!(r0.2, vec![4.0; 5]);
        assert_eq!(r0.3, vec![8.0, -1.0]);
    }

    #[test]
    fn a_missing_peer_is_a_rendezvous_timeout_naming_the_call() {
        let port = crate::free_loopback_port().unwrap();
        let env = LaunchEnv { rank: 0, world_size: 2, local_rank: 0, local_world_size: 2, master_addr: "127.0.0.1".into(), master_port: port };
        let t0 = std::time::Instant::now();
        let err = ProcessGroup::new(&env, Backend::Gloo, Duration::from_secs(2)).err().expect("rank 1 never comes");
        let msg = err.to_string();
        assert!(msg.contains("rendezvous") && msg.contains("rank 0 of 2"), "{msg}");
        assert!(t0.elapsed() < Duration::from_secs(30), "bounded by the timeout: {:?}", t0.elapsed());
    }
}
