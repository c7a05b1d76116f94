#pragma once
/// The parts of serving a session that every frame-publishing daemon (image server, control
/// server) does the same way: Subscribe and Unsubscribe, and answering a grab with a frame.
#include <algorithm>
#include <cstddef>
#include <cstdint>

#include "semservo/net/convert.hpp"
#include "semservo/net/framing.hpp"
#include "semservo/net/session.hpp"

namespace semservo::net {

/// Subscribe: offer frames to `s` from now on (every `decimate`-th, through a frame queue of the
/// depth the client asked for, else `default_queue_depth`); Unsubscribe: stop. Each is answered
/// with an OK Status carrying the request id. Returns false, doing nothing, for any other
/// message. Call on the session's strand (from Service::on_message).
inline bool handle_subscription(const SessionPtr& s, const Envelope& env,
                                std::size_t default_queue_depth) {
  const auto id = env.request_id();
  switch (env.body_case()) {
    case Envelope::kSubscribe: {
      auto& sub = s->subscription();
      sub.active = true;
      sub.decimate = std::max<std::uint32_t>(1, env.subscribe().decimate());
      sub.offered = 0;
      sub.max_frame_bytes = env.subscribe().max_frame_bytes();
      s->set_frame_queue_depth(env.subscribe().queue_depth() ? env.subscribe().queue_depth()
                                                             : default_queue_depth);
      s->send(make_status(v1::OK, "subscribed", id));
      return true;
    }
    case Envelope::kUnsubscribe:
      s->subscription().active = false;
      s->send(make_status(v1::OK, "unsubscribed", id));
      return true;
    default:
      return false;
  }
}

/// Answers request `request_id` on `s` with frame `f` (in line blocks when it is over
/// `max_message_bytes`), or with the Status naming why it cannot be encoded.
inline void send_frame(const SessionPtr& s, const core::FramePtr& f, std::uint64_t request_id,
                       std::size_t max_message_bytes) {
  auto w = encode_frame(f, request_id, max_message_bytes);
  if (w)
    s->send(std::move(w).value());
  else
    s->send(make_status(w.error(), request_id));
}

}  // namespace semservo::net
