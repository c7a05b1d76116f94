# semservo::dashboard: the control server's web dashboard (Boost.Beast HTTP + WebSocket) and
# its page. The chart library (uPlot) and the browser test's driver (playwright-core) come from
# the npm registry: `npm ci` runs in the build tree from the committed package-lock.json, and the
# page plus uPlot's dist files are copied to ${SEMSERVO_DASHBOARD_WEB_ROOT}, which the server
# serves by default.
semservo_add_library(dashboard
  SOURCES
    src/dashboard.cpp
    src/http_util.cpp
    src/login_store.cpp
    src/api.cpp
    src/live_feed.cpp
    src/ws_hub.cpp
  DEPS
    semservo::core
    semservo::auth
    semservo::net
    semservo::control_server
    semservo::tasks
  PRIVATE_DEPS
    semservo::runs
    semservo::vision
    semservo::proto
    nlohmann_json::nlohmann_json
    opencv_imgproc
    opencv_imgcodecs
    spdlog::spdlog
    fmt::fmt
    Boost::url
)

set(SEMSERVO_DASHBOARD_WEB_ROOT ${CMAKE_CURRENT_BINARY_DIR}/www CACHE INTERNAL "the dashboard page in the build tree")
set(SEMSERVO_DASHBOARD_NODE_DIR ${CMAKE_CURRENT_BINARY_DIR}/npm CACHE INTERNAL "node_modules of the dashboard")
set(_web ${CMAKE_CURRENT_SOURCE_DIR}/web)
set(_page_files index.html app.js handling.js style.css)
set(_page_out)
foreach(f ${_page_files})
  add_custom_command(OUTPUT ${SEMSERVO_DASHBOARD_WEB_ROOT}/${f}
    COMMAND ${CMAKE_COMMAND} -E copy ${_web}/${f} ${SEMSERVO_DASHBOARD_WEB_ROOT}/${f}
    DEPENDS ${_web}/${f}
    COMMENT "dashboard page: ${f}")
  list(APPEND _page_out ${SEMSERVO_DASHBOARD_WEB_ROOT}/${f})
endforeach()

find_program(SEMSERVO_NPM npm)
set(_npm_stamp ${SEMSERVO_DASHBOARD_NODE_DIR}/node_modules/.package-lock.json)
set(_vendor ${SEMSERVO_DASHBOARD_WEB_ROOT}/vendor)
if(SEMSERVO_NPM)
  add_custom_command(OUTPUT ${_npm_stamp}
    COMMAND ${CMAKE_COMMAND} -E make_directory ${SEMSERVO_DASHBOARD_NODE_DIR}
    COMMAND ${CMAKE_COMMAND} -E copy ${_web}/package.json ${_web}/package-lock.json ${SEMSERVO_DASHBOARD_NODE_DIR}/
    COMMAND ${SEMSERVO_NPM} ci --no-audit --no-fund --loglevel=error --prefix ${SEMSERVO_DASHBOARD_NODE_DIR}
    COMMAND ${CMAKE_COMMAND} -E touch ${_npm_stamp}
    DEPENDS ${_web}/package.json ${_web}/package-lock.json
    COMMENT "npm ci: uPlot and playwright-core for the dashboard")
  add_custom_command(OUTPUT ${_vendor}/uPlot.iife.min.js ${_vendor}/uPlot.min.css
    COMMAND ${CMAKE_COMMAND} -E make_directory ${_vendor}
    COMMAND ${CMAKE_COMMAND} -E copy ${SEMSERVO_DASHBOARD_NODE_DIR}/node_modules/uplot/dist/uPlot.iife.min.js
            ${SEMSERVO_DASHBOARD_NODE_DIR}/node_modules/uplot/dist/uPlot.min.css
            ${SEMSERVO_DASHBOARD_NODE_DIR}/node_modules/uplot/LICENSE ${_vendor}/
    DEPENDS ${_npm_stamp}
    COMMENT "dashboard page: bundling uPlot")
  list(APPEND _page_out ${_vendor}/uPlot.iife.min.js ${_vendor}/uPlot.min.css)
else()
  message(WARNING "npm not found: the dashboard is built without its charts (scripts/install-deps installs npm)")
endif()
add_custom_target(dashboard_web ALL DEPENDS ${_page_out})
add_dependencies(semservo_dashboard dashboard_web)
target_compile_definitions(semservo_dashboard PRIVATE SEMSERVO_DASHBOARD_WEB_ROOT="${SEMSERVO_DASHBOARD_WEB_ROOT}")
