// The smallest C ABI over PyTorch's c10d that data-parallel training needs: a TCPStore
// rendezvous, a Gloo (CPU) or NCCL (CUDA) process group, and in-place all-reduce (sum),
// broadcast and barrier. libtorch's own classes do the work; this file only catches their C++
// exceptions and turns them into messages, because an exception must never unwind into Rust.
//
// Tensors arrive as `at::Tensor*`, which is what tch's `C_tensor` pointers are (torch-sys's
// torch_api.h: `typedef torch::Tensor *tensor`).
#include <ATen/ATen.h>
#include <torch/csrc/distributed/c10d/PrefixStore.hpp>
#include <torch/csrc/distributed/c10d/ProcessGroupGloo.hpp>
#include <torch/csrc/distributed/c10d/TCPStore.hpp>
#ifdef DIFFPOLICY_NCCL
#include <torch/csrc/distributed/c10d/ProcessGroupNCCL.hpp>
#endif

#include <chrono>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <string>
#include <vector>

namespace {

struct Group {
  c10::intrusive_ptr<c10d::Store> store;
  c10::intrusive_ptr<c10d::Backend> backend;
};

char* copy_message(const std::string& s) {
  char* out = static_cast<char*>(std::malloc(s.size() + 1));
  if (out != nullptr) {
    std::memcpy(out, s.c_str(), s.size() + 1);
  }
  return out;
}

// c10::Error's what() carries a C++ backtrace after the first line when TORCH_SHOW_CPP_STACKTRACES
// is set; its plain message is enough for a user.
std::string message_of(const std::exception& e) {
  if (auto* c = dynamic_cast<const c10::Error*>(&e)) {
    return c->what_without_backtrace();
  }
  return e.what();
}

template <typename F>
int guarded(char** err, F&& f) {
  try {
    f();
    return 0;
  } catch (const std::exception& e) {
    *err = copy_message(message_of(e));
  } catch (...) {
    *err = copy_message("unknown C++ exception in c10d");
  }
  return 1;
}

std::vector<at::Tensor> tensors_of(at::Tensor** ts, size_t n) {
  std::vector<at::Tensor> out;
  out.reserve(n);
  for (size_t i = 0; i < n; ++i) {
    out.push_back(*ts[i]);
  }
  return out;
}

// Starts one collective per tensor, then waits for all of them, so that Gloo's worker threads
// overlap the buckets (as DDP launches its buckets asynchronously).
template <typename Launch>
void run_each(Group* g, at::Tensor** ts, size_t n, Launch&& launch) {
  std::vector<c10::intrusive_ptr<c10d::Work>> works;
  works.reserve(n);
  for (size_t i = 0; i < n; ++i) {
    std::vector<at::Tensor> one{*ts[i]};
    works.push_back(launch(one));
  }
  for (auto& w : works) {
    w->wait();
  }
}

}  // namespace

extern "C" {

// backend: "gloo" or "nccl". Returns null and sets *err on failure.
void* dp_c10d_new(const char* backend, const char* addr, int loopback, int port, int rank, int world, long long timeout_ms, char** err) {
  Group* out = nullptr;
  guarded(err, [&] {
    const auto timeout = std::chrono::milliseconds(timeout_ms);
    c10d::TCPStoreOptions o;
    o.port = static_cast<uint16_t>(port);
    o.isServer = rank == 0;
    o.numWorkers = world;
    o.waitWorkers = true;
    o.timeout = timeout;
    auto tcp = c10::make_intrusive<c10d::TCPStore>(std::string(addr), o);
    // One prefix per group, as torch.distributed's default group uses.
    c10::intrusive_ptr<c10d::Store> store = c10::make_intrusive<c10d::PrefixStore>("diffpolicy/0", tcp);
    const std::string name(backend);
    c10::intrusive_ptr<c10d::Backend> pg;
    if (name == "gloo") {
      auto opts = c10d::ProcessGroupGloo::Options::create_default(timeout);
      // Gloo's default device binds to the address this machine's hostname resolves to; a
      // loopback rendezvous (one machine) binds the loopback address itself, so that a machine
      // whose hostname does not resolve still trains.
      if (loopback) {
        opts->devices = {c10d::ProcessGroupGloo::createDeviceForHostname(std::string(addr))};
      }
      pg = c10::make_intrusive<c10d::ProcessGroupGloo>(store, rank, world, opts);
    } else if (name == "nccl") {
#ifdef DIFFPOLICY_NCCL
      auto opts = c10d::ProcessGroupNCCL::Options::create();
      opts->timeout = timeout;
      pg = c10::make_intrusive<c10d::ProcessGroupNCCL>(store, rank, world, opts);
#else
      throw std::runtime_error("this build has no NCCL backend: build with DIFFPOLICY_CUDA=1 (docs/DISTRIBUTED.md)");
#endif
    } else {
      throw std::runtime_error("unknown c10d backend '" + name + "' (gloo or nccl)");
    }
    out = new Group{store, pg};
  });
  return out;
}

void dp_c10d_free(void* g) {
  delete static_cast<Group*>(g);
}

void dp_c10d_free_message(char* s) {
  std::free(s);
}

// Sums each tensor across ranks, in place.
int dp_c10d_all_reduce_sum(void* g, at::Tensor** ts, size_t n, char** err) {
  auto* group = static_cast<Group*>(g);
  return guarded(err, [&] {
    run_each(group, ts, n, [&](std::vector<at::Tensor>& one) {
      c10d::AllreduceOptions opts;
      opts.reduceOp = c10d::ReduceOp::SUM;
      return group->backend->allreduce(one, opts);
    });
  });
}

// Copies `root`'s value of each tensor into every rank's, in place.
int dp_c10d_broadcast(void* g, at::Tensor** ts, size_t n, int root, char** err) {
  auto* group = static_cast<Group*>(g);
  return guarded(err, [&] {
    run_each(group, ts, n, [&](std::vector<at::Tensor>& one) {
      c10d::BroadcastOptions opts;
      opts.rootRank = root;
      return group->backend->broadcast(one, opts);
    });
  });
}

int dp_c10d_barrier(void* g, char** err) {
  auto* group = static_cast<Group*>(g);
  return guarded(err, [&] { group->backend->barrier()->wait(); });
}

}  // extern "C"
