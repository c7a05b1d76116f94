// Nanopositioning tasks (thesis chapter 5): stage-to-image calibration (cVp), hysteresis
// identification from images, teach-by-showing of the desired image I*, and the photometric
// and Fourier visual servoing loops that bring the stage back to I*.
//
// The calibration, the hysteresis models and I* are kept in the task service's ServoSession
// between runs (and written into each run directory), so a session goes calibrate -> teach ->
// servo. The stage access is in servo_rig.cpp, the calibration tasks in servo_calibration.cpp,
// teach and the servo loops in servo_positioning.cpp.
#include "semservo/tasks/builtin.hpp"
#include "servo_rig.hpp"

namespace semservo::tasks {

core::Status register_servo_tasks(TaskRegistry& reg, ServoSession& session) {
  if (auto st = servo::register_calibration_tasks(reg, session)) return st;
  return servo::register_positioning_tasks(reg, session);
}

}  // namespace semservo::tasks
