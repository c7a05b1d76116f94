#pragma once
/// The dashboard's HTTP routes: the page files, login, and the JSON API (status, the latest
/// frame, tasks, device commands), each checked against the caller's role as the client
/// protocol checks it.
#include <optional>
#include <string>

#include <nlohmann/json.hpp>

#include "semservo/dashboard/dashboard.hpp"
#include "semservo/dashboard/http_util.hpp"
#include "semservo/dashboard/login_store.hpp"

namespace semservo::v1 {
class Envelope;
}

namespace semservo::dashboard {

/// Thread safety: handle() and status_json() may run on several worker threads at once.
class Api {
 public:
  /// `runner` may be null: the task routes then answer 503.
  Api(const DashboardOptions& options, LoginStore& logins, control_server::ImageLink& link,
      tasks::TaskRunner* runner)
      : opts_(options), logins_(logins), link_(link), runner_(runner) {}

  /// Answers one request; an exception becomes a 500 naming it.
  Reply handle(const Request& req, const std::string& peer);
  /// Link, runs, devices and the motion lease, as /api/status answers.
  nlohmann::json status_json();

 private:
  Reply route(const Request& req, const std::string& peer);
  /// Refuses what no route may take: foreign Host names without keys, cross-origin or
  /// non-JSON POSTs; nullopt lets the request through.
  std::optional<Reply> screen(const Request& req, const std::string& path, const std::string& peer);
  Reply logged_in_route(const Request& req, const std::string& path, const Who& w,
                        const std::string& peer);
  Reply post_route(const std::string& path, const Who& w, const nlohmann::json& body,
                   const std::string& peer);
  Reply refused(const Who& w, const v1::Envelope& env, const std::string& peer,
                const core::Status& st);
  Reply start_task(const Who& w, const nlohmann::json& body, const std::string& peer);
  Reply cancel_task(const Who& w, const nlohmann::json& body, const std::string& peer);
  Reply device(const Who& w, const nlohmann::json& body, const std::string& peer);
  /// `?id=RUN`: the run's resolved parameters, summary (null while it runs) and, for
  /// pick-and-place, its placement (null until measured), from its run directory.
  Reply run_record(const Request& req);
  /// The latest frame as JPEG; `?destripe=1` the corrected view (display only).
  Reply frame_jpeg(const Request& req);

  const DashboardOptions& opts_;
  LoginStore& logins_;
  control_server::ImageLink& link_;
  tasks::TaskRunner* runner_;
};

}  // namespace semservo::dashboard
