#include "semservo/tasks/lease.hpp"

#include <stdexcept>

namespace semservo::tasks {

HardwareLease::Guard& HardwareLease::Guard::operator=(Guard&& o) noexcept {
  if (this != &o) {
    release();
    lease_ = o.lease_;
    o.lease_ = nullptr;
  }
  return *this;
}

void HardwareLease::Guard::release() noexcept {
  if (lease_ == nullptr) return;
  std::lock_guard lock(lease_->m_);
  lease_->holder_.reset();
  lease_ = nullptr;
}

std::optional<HardwareLease::Holder> HardwareLease::holder() const {
  std::lock_guard lock(m_);
  return holder_;
}

HardwareLease::Guard HardwareLease::acquire(Holder who) {
  std::lock_guard lock(m_);
  if (holder_) throw std::logic_error("the hardware lease is already held by " + holder_->id());
  holder_ = std::move(who);
  return Guard(this);
}

}  // namespace semservo::tasks
