#include "semservo/client/client.hpp"

#include <future>
#include <utility>

#include <fmt/format.h>
#include <boost/asio/co_spawn.hpp>
#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/io_context.hpp>

#include "semservo/core/process.hpp"
#include "semservo/net/convert.hpp"

namespace semservo::client {
namespace asio = boost::asio;
namespace pb = semservo::v1;
using core::Errc;
using core::Error;
using net::Envelope;

struct Client::Io {
  asio::io_context ctx;
  asio::executor_work_guard<asio::io_context::executor_type> guard{ctx.get_executor()};
  std::thread thread{[this] {
    core::name_this_thread("client-net");
    ctx.run();
  }};
  ~Io() {
    guard.reset();
    ctx.stop();
    if (thread.joinable()) thread.join();
  }
};

Client::Client(ClientOptions opts)
    : opts_(std::move(opts)), io_(std::make_unique<Io>()), io_thread_(io_->thread.get_id()) {}

Client::~Client() {
  close();
  io_.reset();
}

core::Status Client::connect(const std::string& endpoint, std::chrono::milliseconds timeout) {
  auto ep = net::parse_endpoint(endpoint);
  if (!ep) return ep.error();
  return connect(ep->host, ep->port, timeout);
}

core::Status Client::connect(const std::string& host, std::uint16_t port,
                             std::chrono::milliseconds timeout) {
  close();
  net::ConnectOptions co;
  co.server = {host, port};
  co.timeout = timeout;
  co.session = opts_.session;
  co.software = opts_.software;
  co.peer_kind = "client";
  co.server_kind = opts_.server_kind;
  co.authenticate = opts_.authenticate;
  co.tls = opts_.tls;
  co.tls_server_name = opts_.tls_server_name;
  auto p = std::make_shared<std::promise<core::Result<net::ConnectionPtr>>>();
  auto fut = p->get_future();
  asio::co_spawn(
      io_->ctx,
      [this, p, co]() -> asio::awaitable<void> {
        auto r = co_await net::Connection::connect(
            io_->ctx.get_executor(), co, [this](Envelope&& env) { on_unsolicited(std::move(env)); },
            [](const Error&) {});
        p->set_value(std::move(r));
      },
      [p](std::exception_ptr e) {
        if (!e) return;
        try {
          std::rethrow_exception(e);
        } catch (const std::exception& ex) {
          p->set_value(Error{Errc::internal, ex.what()});
        }
      });
  auto r = fut.get();
  if (!r) return r.error();
  (*r)->set_frame_handler([this](core::FramePtr f) { on_frame(std::move(f)); });
  std::lock_guard lk(m_);
  conn_ = *r;
  return {};
}

void Client::close() {
  net::ConnectionPtr c;
  {
    std::lock_guard lk(m_);
    c = std::move(conn_);
    conn_.reset();
  }
  if (c) c->close();
}

bool Client::connected() const {
  std::lock_guard lk(m_);
  return conn_ && !conn_->closed();
}

v1::Hello Client::hello() const {
  std::lock_guard lk(m_);
  return conn_ ? conn_->server_hello() : v1::Hello{};
}

core::Result<Envelope> Client::request(Envelope env, std::chrono::milliseconds timeout) {
  net::ConnectionPtr c;
  {
    std::lock_guard lk(m_);
    c = conn_;
  }
  if (!c || c->closed())
    return Error{Errc::unavailable, fmt::format("not connected to the {}", opts_.server_kind)};
  auto p = std::make_shared<std::promise<core::Result<Envelope>>>();
  auto fut = p->get_future();
  c->request(std::move(env), timeout,
             [p](core::Result<Envelope> r) { p->set_value(std::move(r)); });
  return fut.get();
}

core::Result<Envelope> Client::call(Envelope env, std::chrono::milliseconds timeout,
                                    Envelope::BodyCase want) {
  auto r = request(std::move(env), timeout);
  if (!r) return r.error();
  if (r->body_case() == want) return r;
  if (r->body_case() == Envelope::kStatus) {
    if (r->status().code() != pb::OK || want != Envelope::kStatus) {
      auto e = net::from_proto(r->status());
      if (e) return e;
    }
    return r;
  }
  return Error{Errc::protocol_error,
               fmt::format("the {} answered with {}", opts_.server_kind, net::body_name(*r))};
}

core::Result<v1::ServerStatus> Client::status() {
  Envelope env;
  env.mutable_status_request();
  auto r = call(std::move(env), opts_.request_timeout, Envelope::kServerStatus);
  if (!r) return r.error();
  return r->server_status();
}

core::Result<core::FramePtr> Client::grab(bool wait_new, std::chrono::milliseconds timeout) {
  Envelope env;
  env.mutable_grab()->set_wait_new(wait_new);
  env.mutable_grab()->set_timeout_ms(static_cast<std::uint32_t>(timeout.count()));
  const std::uint64_t want_seq = acked_sequence_.load(), want_gen = acked_generation_.load();
  net::ConnectionPtr c;
  {
    std::lock_guard lk(m_);
    c = conn_;
  }
  if (!c || c->closed())
    return Error{Errc::unavailable, fmt::format("not connected to the {}", opts_.server_kind)};
  // A frame over the message limit arrives in line blocks, reassembled by the connection.
  auto p = std::make_shared<std::promise<core::Result<core::FramePtr>>>();
  auto fut = p->get_future();
  c->request_frame(std::move(env), timeout + std::chrono::milliseconds(2000),
                   [p](core::Result<core::FramePtr> r) { p->set_value(std::move(r)); });
  auto f = fut.get();
  if (!f || !wait_new) return f;
  const auto& h = (*f)->header;
  if (h.sequence < want_seq || h.settings_generation < want_gen)
    return Error{
        Errc::failed_precondition,
        fmt::format(
            "the {} answered grab --new with frame #{} (settings generation {}), scanned before "
            "the settings it acknowledged took effect (from frame #{}, generation {})",
            opts_.server_kind, h.sequence, h.settings_generation, want_seq, want_gen)};
  return f;
}

core::Result<std::vector<v1::ParamInfo>> Client::get_all_params() {
  Envelope env;
  env.mutable_get_param()->set_name("all");
  auto r = call(std::move(env), opts_.request_timeout, Envelope::kGetParamReply);
  if (!r) return r.error();
  return std::vector<v1::ParamInfo>(r->get_param_reply().params().begin(),
                                    r->get_param_reply().params().end());
}

core::Result<v1::ParamInfo> Client::get_param(const std::string& name) {
  Envelope env;
  env.mutable_get_param()->set_name(name);
  auto r = call(std::move(env), opts_.request_timeout, Envelope::kGetParamReply);
  if (!r) return r.error();
  if (r->get_param_reply().params_size() != 1)
    return Error{Errc::protocol_error, fmt::format("expected one parameter for '{}', got {}", name,
                                                   r->get_param_reply().params_size())};
  return r->get_param_reply().params(0);
}

core::Result<v1::SetParamReply> Client::set_param(const std::string& name, double value) {
  Envelope env;
  env.mutable_set_param()->set_name(name);
  env.mutable_set_param()->mutable_value()->set_number(value);
  auto r = call(std::move(env), opts_.request_timeout, Envelope::kSetParamReply);
  if (!r) return r.error();
  const auto& rep = r->set_param_reply();
  for (auto [slot, v] : {std::pair{&acked_sequence_, rep.effective_from_sequence()},
                         std::pair{&acked_generation_, rep.settings_generation()}}) {
    std::uint64_t cur = slot->load();
    while (cur < v && !slot->compare_exchange_weak(cur, v)) {
    }
  }
  return rep;
}

core::Result<std::string> Client::truth_json() {
  auto r = truth(v1::TruthRequest{});
  if (!r) return r.error();
  return r->json();
}

core::Result<v1::TruthReply> Client::truth(const v1::TruthRequest& request) {
  Envelope env;
  *env.mutable_truth_request() = request;
  auto r = call(std::move(env), opts_.request_timeout, Envelope::kTruthReply);
  if (!r) return r.error();
  return r->truth_reply();
}

core::Status Client::do_subscribe(std::uint32_t depth, std::uint32_t decimate,
                                  std::uint64_t max_frame_bytes) {
  Envelope env;
  env.mutable_subscribe()->set_queue_depth(depth);
  env.mutable_subscribe()->set_decimate(decimate);
  env.mutable_subscribe()->set_max_frame_bytes(max_frame_bytes);
  auto r = call(std::move(env), opts_.request_timeout, Envelope::kStatus);
  if (!r) return r.error();
  return {};
}

core::Status Client::subscribe(std::shared_ptr<core::FrameQueue> queue, std::uint32_t depth,
                               std::uint32_t decimate, std::uint64_t max_frame_bytes) {
  if (!queue) return {Errc::invalid_argument, "subscribe: no queue given"};
  {
    std::lock_guard lk(m_);
    queue_ = std::move(queue);
    callback_ = nullptr;
  }
  wait_for_callbacks();
  return do_subscribe(depth, decimate, max_frame_bytes);
}

core::Status Client::subscribe(FrameCallback callback, std::uint32_t depth, std::uint32_t decimate,
                               std::uint64_t max_frame_bytes) {
  if (!callback) return {Errc::invalid_argument, "subscribe: no callback given"};
  {
    std::lock_guard lk(m_);
    callback_ = std::move(callback);
    queue_.reset();
  }
  wait_for_callbacks();
  return do_subscribe(depth, decimate, max_frame_bytes);
}

core::Status Client::unsubscribe() {
  Envelope env;
  env.mutable_unsubscribe();
  auto r = call(std::move(env), opts_.request_timeout, Envelope::kStatus);
  {
    std::lock_guard lk(m_);
    queue_.reset();
    callback_ = nullptr;
  }
  wait_for_callbacks();
  if (!r) return r.error();
  return {};
}

void Client::set_message_handler(MessageHandler h) {
  MessageHandler old;
  {
    std::lock_guard lk(m_);
    old = std::exchange(handler_, std::move(h));
  }
  wait_for_callbacks();
}

void Client::wait_for_callbacks() {
  // A callback copies what it calls under m_ while holding callback_m_, so once this lock is
  // had, a callback that saw the old value has returned and later ones see the new one.
  if (std::this_thread::get_id() == io_thread_) return;
  std::lock_guard lk(callback_m_);
}

void Client::on_unsolicited(Envelope&& env) {
  if (env.body_case() == Envelope::kFrame) {
    auto f = net::frame_from_proto(env.frame());
    if (f) on_frame(std::move(f).value());
    return;
  }
  std::lock_guard calling(callback_m_);
  MessageHandler h;
  {
    std::lock_guard lk(m_);
    h = handler_;
  }
  if (h) h(env);
}

void Client::on_frame(core::FramePtr f) {
  const auto seq = f->header.sequence;
  const auto last = last_sequence_.exchange(seq);
  if (last && seq > last + 1) sequence_gaps_ += seq - last - 1;
  ++frames_received_;
  std::lock_guard calling(callback_m_);
  std::shared_ptr<core::FrameQueue> q;
  FrameCallback cb;
  {
    std::lock_guard lk(m_);
    q = queue_;
    cb = callback_;
  }
  if (q) q->push(f);
  if (cb) cb(f);
}

}  // namespace semservo::client
