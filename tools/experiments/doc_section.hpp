#pragma once
// Regenerates one "## " section of a results page in place, so an experiment that is run on its
// own (a subcommand) updates its section without re-running the rest of the page.
#include <filesystem>
#include <fstream>
#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>

namespace semservo::experiments {

/// The whole text of a file; empty when it cannot be read.
inline std::string read_text(const std::filesystem::path& path) {
  std::ifstream in(path);
  std::ostringstream ss;
  if (in) ss << in.rdbuf();
  return ss.str();
}

/// Where the section of `doc` that starts with the line `heading` begins and ends (the start of
/// the next "## " heading, or the end); npos, npos when there is none. "## B" does not match
/// "## Bee": only a whole heading line counts.
inline std::pair<std::size_t, std::size_t> doc_section_span(const std::string& doc,
                                                            const std::string& heading) {
  std::size_t at = doc.rfind(heading + "\n", 0) == 0 ? 0 : doc.find("\n" + heading + "\n");
  if (at == std::string::npos) return {std::string::npos, std::string::npos};
  if (at > 0) ++at;
  const std::size_t next = doc.find("\n## ", at + heading.size());
  return {at, next == std::string::npos ? doc.size() : next + 1};
}

/// The text of the section of `doc` that starts with `heading`, up to the next "## " heading
/// (trailing blank lines dropped); empty when there is none.
inline std::string doc_section(const std::string& doc, const std::string& heading) {
  const auto [at, end] = doc_section_span(doc, heading);
  if (at == std::string::npos) return {};
  std::string body = doc.substr(at, end - at);
  while (!body.empty() && body.back() == '\n') body.pop_back();
  return body + "\n";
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
  const auto [at, end] = doc_section_span(doc, heading);
  if (at == std::string::npos) {
    while (!doc.empty() && doc.back() == '\n') doc.pop_back();
    doc += (doc.empty() ? "" : "\n\n") + body;
  } else {
    const std::string rest = doc.substr(end);
    doc = doc.substr(0, at) + body + (rest.empty() ? "" : "\n" + rest);
  }
  std::ofstream out(page);
  if (!out) throw std::runtime_error("cannot write " + page.string());
  out << doc;
}

}  // namespace semservo::experiments
