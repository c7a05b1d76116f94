#pragma once
// Regenerates one "## " section of a results page in place, so an experiment that is run on its
// own (a subcommand) updates its section without re-running the rest of the page.
#include <filesystem>
#include <fstream>
#include <sstream>
#include <stdexcept>
#include <string>

namespace semservo::experiments {

/// The whole text of a file; empty when it cannot be read.
inline std::string read_text(const std::filesystem::path& path) {
  std::ifstream in(path);
  std::ostringstream ss;
  if (in) ss << in.rdbuf();
  return ss.str();
}

/// Replaces the section of `page` that starts with the line `heading` ("## ...") up to the next
/// "## " heading (or the end) by `text`, which must start with that heading; appends it when the
/// page has no such section, and creates the page when it does not exist.
inline void replace_doc_section(const std::filesystem::path& page, const std::string& heading,
                                const std::string& text) {
  if (text.rfind(heading, 0) != 0)
    throw std::invalid_argument("replace_doc_section: text must start with '" + heading + "'");
  std::string doc = read_text(page);
  std::string body = text;
  while (!body.empty() && body.back() == '\n') body.pop_back();
  body += '\n';
  std::size_t at = doc.rfind(heading + "\n", 0) == 0 ? 0 : doc.find("\n" + heading + "\n");
  if (at == std::string::npos) {
    while (!doc.empty() && doc.back() == '\n') doc.pop_back();
    doc += (doc.empty() ? "" : "\n\n") + body;
  } else {
    if (at > 0) ++at;
    const std::size_t next = doc.find("\n## ", at + heading.size());
    const std::string rest = next == std::string::npos ? "" : doc.substr(next + 1);
    doc = doc.substr(0, at) + body + (rest.empty() ? "" : "\n" + rest);
  }
  std::ofstream out(page);
  if (!out) throw std::runtime_error("cannot write " + page.string());
  out << doc;
}

}  // namespace semservo::experiments
