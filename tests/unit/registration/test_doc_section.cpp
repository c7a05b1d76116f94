// replace_doc_section (tools/experiments/doc_section.hpp): an experiment run on its own rewrites
// its "## " section of a results page and leaves the rest as it was.
#include <catch2/catch.hpp>

#include <filesystem>
#include <fstream>
#include <string>

#include "doc_section.hpp"

TEST_CASE("replace_doc_section replaces, appends and creates one section", "[unit]") {
  namespace fs = std::filesystem;
  const fs::path page = fs::temp_directory_path() / "semservo_test_doc_section.md";
  fs::remove(page);
  using semservo::experiments::replace_doc_section;
  auto read = [](const fs::path& p) { return semservo::experiments::read_text(p); };
  replace_doc_section(page, "## B", "## B\n\nfirst\n");  // creates
  CHECK(read(page) == "## B\n\nfirst\n");
  std::ofstream(page) << "# Page\n\n## A\n\na\n\n## B\n\nold\n\n## C\n\nc\n";
  replace_doc_section(page, "## B", "## B\n\nnew\n");  // replaces in the middle
  CHECK(read(page) == "# Page\n\n## A\n\na\n\n## B\n\nnew\n\n## C\n\nc\n");
  replace_doc_section(page, "## D", "## D\n\nd\n\n\n");  // appends
  CHECK(read(page) == "# Page\n\n## A\n\na\n\n## B\n\nnew\n\n## C\n\nc\n\n## D\n\nd\n");
  replace_doc_section(page, "## D", "## D\n\nd2\n");  // replaces the last
  CHECK(read(page) == "# Page\n\n## A\n\na\n\n## B\n\nnew\n\n## C\n\nc\n\n## D\n\nd2\n");
  // "## B" must not match "## Bee": only a whole heading line counts.
  std::ofstream(page) << "## Bee\n\nx\n";
  replace_doc_section(page, "## B", "## B\n\ny\n");
  CHECK(read(page) == "## Bee\n\nx\n\n## B\n\ny\n");
  CHECK_THROWS_WITH(replace_doc_section(page, "## B", "text without the heading"),
                    Catch::Contains("must start with"));
  fs::remove(page);
}

TEST_CASE("doc_section reads one section back, or nothing", "[unit]") {
  using semservo::experiments::doc_section;
  const std::string doc = "# Page\n\n## A\n\na\n\n## B\n\nb\n\n\n## C\n\nc\n";
  CHECK(doc_section(doc, "## A") == "## A\n\na\n");
  CHECK(doc_section(doc, "## B") == "## B\n\nb\n");
  CHECK(doc_section(doc, "## C") == "## C\n\nc\n");  // the last, up to the end
  CHECK(doc_section(doc, "## D").empty());
  CHECK(doc_section("## Bee\n\nx\n", "## B").empty());                 // a whole heading line only
  CHECK(doc_section("## B\n\nfirst\n", "## B") == "## B\n\nfirst\n");  // at the start
}
