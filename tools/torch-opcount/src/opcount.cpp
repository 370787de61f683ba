// A global RecordFunction observer that counts operator calls: only the
// outermost ones of each thread (those the Rust code dispatched, or that
// autograd's engine ran for a backward node), not the ops an op calls
// inside itself, so the count is what dispatch overhead scales with.
// Optionally it also times each outermost call by name (backward nodes
// included, as one entry each), for a table of where the time goes.
#include <ATen/record_function.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

namespace {
std::atomic<uint64_t> g_ops{0};
std::atomic<bool> g_installed{false};
std::atomic<bool> g_timing{false};
at::CallbackHandle g_handle = 0;
thread_local int t_depth = 0;  // FUNCTION-scope nesting
thread_local int t_timed_depth = 0;  // any observed scope

struct Entry {
  uint64_t calls = 0;
  uint64_t nanos = 0;
};
std::mutex g_mutex;
std::map<std::string, Entry> g_table;

struct Timed : at::ObserverContext {
  std::chrono::steady_clock::time_point start;
  bool outer = false;
};

std::unique_ptr<at::ObserverContext> on_start(const at::RecordFunction& fn) {
  bool function = fn.scope() == at::RecordScope::FUNCTION;
  if (function) {
    if (t_depth == 0) {
      g_ops.fetch_add(1, std::memory_order_relaxed);
    }
    ++t_depth;
  }
  if (!g_timing.load(std::memory_order_relaxed)) {
    return nullptr;
  }
  auto ctx = std::make_unique<Timed>();
  ctx->outer = t_timed_depth == 0;
  ++t_timed_depth;
  ctx->start = std::chrono::steady_clock::now();
  return ctx;
}

void on_end(const at::RecordFunction& fn, at::ObserverContext* ctx) {
  if (fn.scope() == at::RecordScope::FUNCTION) {
    --t_depth;
  }
  if (ctx == nullptr) {
    return;
  }
  auto* timed = static_cast<Timed*>(ctx);
  --t_timed_depth;
  if (!timed->outer) {
    return;
  }
  auto ns = std::chrono::duration_cast<std::chrono::nanoseconds>(
                std::chrono::steady_clock::now() - timed->start)
                .count();
  std::lock_guard<std::mutex> lock(g_mutex);
  auto& e = g_table[fn.name()];
  e.calls += 1;
  e.nanos += static_cast<uint64_t>(ns);
}
}  // namespace

extern "C" {
// Installs the observer (once) and enables it.
void bimrl_opcount_enable() {
  if (!g_installed.exchange(true)) {
    g_handle = at::addGlobalCallback(
        at::RecordFunctionCallback(on_start, on_end)
            .scopes({at::RecordScope::FUNCTION,
                     at::RecordScope::BACKWARD_FUNCTION}));
  } else {
    at::reenableCallback(g_handle);
  }
}

// Disables it (timed passes run with it off: observing slows every op).
void bimrl_opcount_disable() {
  if (g_installed.load()) {
    at::disableCallback(g_handle);
  }
}

uint64_t bimrl_opcount_get() { return g_ops.load(std::memory_order_relaxed); }

// Starts (non-zero) or stops timing outermost calls by name; starting
// clears the table.
void bimrl_opcount_timing(int on) {
  if (on) {
    std::lock_guard<std::mutex> lock(g_mutex);
    g_table.clear();
  }
  g_timing.store(on != 0);
}

// Writes the `top` entries with the most time as "name\tcalls\tnanos\n"
// lines into buf (NUL-terminated, truncated to len); returns the length
// the whole text needs.
size_t bimrl_opcount_table(char* buf, size_t len, size_t top) {
  std::vector<std::pair<std::string, Entry>> rows;
  {
    std::lock_guard<std::mutex> lock(g_mutex);
    rows.assign(g_table.begin(), g_table.end());
  }
  std::sort(rows.begin(), rows.end(), [](const auto& a, const auto& b) {
    return a.second.nanos > b.second.nanos;
  });
  std::string text;
  for (size_t i = 0; i < rows.size() && i < top; ++i) {
    text += rows[i].first + "\t" + std::to_string(rows[i].second.calls) +
            "\t" + std::to_string(rows[i].second.nanos) + "\n";
  }
  if (len > 0) {
    size_t n = std::min(len - 1, text.size());
    std::memcpy(buf, text.data(), n);
    buf[n] = '\0';
  }
  return text.size();
}
}
