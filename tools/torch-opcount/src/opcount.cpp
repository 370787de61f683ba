// A global RecordFunction observer that counts operator calls: only the
// outermost ones of each thread (those the Rust code dispatched, or that
// autograd's engine ran for a backward node), not the ops an op calls
// inside itself, so the count is what dispatch overhead scales with.
#include <ATen/record_function.h>

#include <atomic>
#include <cstdint>
#include <memory>

namespace {
std::atomic<uint64_t> g_ops{0};
std::atomic<bool> g_installed{false};
at::CallbackHandle g_handle = 0;
thread_local int t_depth = 0;

std::unique_ptr<at::ObserverContext> on_start(const at::RecordFunction&) {
  if (t_depth == 0) {
    g_ops.fetch_add(1, std::memory_order_relaxed);
  }
  ++t_depth;
  return nullptr;
}

void on_end(const at::RecordFunction&, at::ObserverContext*) { --t_depth; }
}  // namespace

extern "C" {
// Installs the observer (once) and enables it.
void bimrl_opcount_enable() {
  if (!g_installed.exchange(true)) {
    g_handle = at::addGlobalCallback(
        at::RecordFunctionCallback(on_start, on_end)
            .scopes({at::RecordScope::FUNCTION}));
  } else {
    at::reenableCallback(g_handle);
  }
}

// Disables it (RecordFunction then costs what it costs without observers
// of this scope, so timed passes run with it off).
void bimrl_opcount_disable() {
  if (g_installed.load()) {
    at::disableCallback(g_handle);
  }
}

uint64_t bimrl_opcount_get() { return g_ops.load(std::memory_order_relaxed); }
}
