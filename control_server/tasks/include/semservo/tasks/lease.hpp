#pragma once
/// The hardware lease: at most one user moves hardware at a time, either a run (a task
/// registered with moves_hardware) or a manual device command. A Guard holds it and gives it
/// back when it goes, so an early return or an exception cannot leave it taken.
#include <mutex>
#include <optional>
#include <string>

namespace semservo::tasks {

/// Thread safety: every member may be called from any thread. holder() followed by acquire()
/// is only race-free when every acquirer serialises on a mutex of its own (the runner's).
class HardwareLease {
 public:
  /// Who holds the lease.
  struct Holder {
    enum class Kind { run, manual };
    Kind kind = Kind::manual;
    std::string run_id;  ///< for Kind::run

    static Holder run(std::string id) { return {Kind::run, std::move(id)}; }
    static Holder manual() { return {Kind::manual, {}}; }
    bool is_manual() const { return kind == Kind::manual; }
    /// The run id, or "manual" for a manual device command.
    std::string id() const { return is_manual() ? "manual" : run_id; }
  };

  /// Releases the lease it holds when destroyed; an empty guard holds none.
  class Guard {
   public:
    Guard() = default;
    Guard(Guard&& o) noexcept : lease_(o.lease_) { o.lease_ = nullptr; }
    Guard& operator=(Guard&& o) noexcept;
    Guard(const Guard&) = delete;
    Guard& operator=(const Guard&) = delete;
    ~Guard() { release(); }
    /// Gives the lease back now (no-op for an empty guard).
    void release() noexcept;
    explicit operator bool() const { return lease_ != nullptr; }

   private:
    friend class HardwareLease;
    explicit Guard(HardwareLease* lease) : lease_(lease) {}
    HardwareLease* lease_ = nullptr;
  };

  HardwareLease() = default;
  HardwareLease(const HardwareLease&) = delete;
  HardwareLease& operator=(const HardwareLease&) = delete;

  /// The current holder, if the lease is taken.
  std::optional<Holder> holder() const;
  /// Takes the lease for `who`. Precondition: it is free (check holder() first); throws
  /// std::logic_error otherwise. The lease must outlive the guard.
  [[nodiscard]] Guard acquire(Holder who);

 private:
  mutable std::mutex m_;
  std::optional<Holder> holder_;
};

}  // namespace semservo::tasks
