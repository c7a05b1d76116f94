#pragma once
// The pick-and-place task's shared parts (issue L): the handling cell as the task drives it
// (stage volts, manipulator steps, gripper opening and force, fresh frames, health), what the
// calibration measured and what each phase hands to the next. Private to semservo::tasks.
#include <array>
#include <cmath>
#include <limits>
#include <optional>
#include <string>
#include <vector>

#include <Eigen/Core>
#include <Eigen/LU>
#include <opencv2/core.hpp>

#include "semservo/core/error.hpp"
#include "semservo/tasks/fresh_frame_gate.hpp"
#include "semservo/tasks/task.hpp"
#include "semservo/vision/part_locator.hpp"
#include "semservo/vision/registration.hpp"

namespace semservo::tasks::handling {

using Eigen::Matrix2d;
using Eigen::Vector2d;

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

/// The phases in the order they run; progress messages start with their names.
enum class Phase { locate = 1, align, approach, grasp, carry, release, verify };
const char* phase_name(Phase p);

/// The task's parameters (the contract in docs/tasks/pick-and-place.md).
struct PickPlaceParams {
  double target_dx_um = 20, target_dy_um = 0;
  double target_rotation_deg = kNaN;  ///< NaN: the fingers' angle (the jaws square the part)
  std::string part_roi, part_template;
  double part_size_um = 6;
  double grip_force_un = 4, max_force_un = 8;
  double approach_margin_um = 3, lift_um = 15;
  std::string release_strategy = "both";
  double min_snr_db = kNaN;
  static PickPlaceParams from(const Params& p);
};

/// One frame with what was found in it.
struct Scene {
  core::FramePtr frame;
  std::optional<vision::FingerTips> tips;
  std::optional<vision::PartPose> part;
  bool tips_seen = false;  ///< located in this frame (not kept from an earlier one)
  double pixel_um = 0;
  /// Part minus tips centre, px (NaN when either is missing).
  Vector2d rel_px() const;
};

/// What the start of the run measured.
struct Calibration {
  Matrix2d manip_px_per_step = Matrix2d::Zero();  ///< tips displacement per x/y step
  Matrix2d stage_px_per_v = Matrix2d::Zero();     ///< substrate displacement per volt
  /// Image px of a substrate displacement of one um along each stage axis (columns).
  Matrix2d stage_px_per_um = Matrix2d::Zero();
  double z_um_per_step = 0.02;     ///< MM3A z step (lowers the tips), refined by depth from focus
  double stiffness_un_per_um = 2;  ///< force per um of closing past contact, from the readings
};

/// What one phase leaves for the next.
struct Plan {
  vision::PartPose part0;  ///< the part as located at the start
  Vector2d part0_px{kNaN, kNaN};
  double part_width_um = 6;  ///< across the jaws
  std::optional<vision::PartTemplate> templ;
  /// Taught at the end of the alignment: between closed jaws segmentation merges the part with
  /// the fingers, so the held part is followed by template match.
  std::optional<vision::PartTemplate> held_templ;
  double grasp_opening_um = kNaN;        ///< commanded opening at the target grip force
  double grip_reading_un = 0;            ///< force read at the grip
  Vector2d held_rel_px{kNaN, kNaN};      ///< part minus tips while held
  Vector2d held_part_px{kNaN, kNaN};     ///< the held part in the image
  Vector2d aligned_part_px{kNaN, kNaN};  ///< the part at the end of the alignment
  double aligned_tips_x_px = kNaN;       ///< the jaws' centre line then
  double squeezed_part_y_px = kNaN;      ///< the part along the fingers when the jaws took it
  double jaw_angle_deg = kNaN;           ///< a squeezed part's angle: the jaws' faces
  double part_contrast = 1;              ///< the free part's grey level over the substrate's
  double held_angle_deg = kNaN;          ///< part angle (image axes) while held
  long z_lift_steps = 0;                 ///< steps raised after the grasp
  Vector2d substrate_px{0, 0};           ///< substrate displacement since the start (measured)
  cv::Mat substrate_ref;                 ///< the substrate reference frame of that measurement
  cv::Rect substrate_roi;
  Vector2d substrate_ref_offset_px{0, 0};        ///< displacement at substrate_ref
  Vector2d substrate_last_px{0, 0};              ///< displacement at the last measurement
  cv::Rect start_part_box;                       ///< the part at the start
  std::optional<vision::FingerTips> start_tips;  ///< the tips at the start
  bool restarted = false;                        ///< the start moved to the end of the alignment
  bool sticking = false, released = false;
};

/// The cell: devices, frames and records of one run. Every motion command goes through it, so
/// each is followed by a fresh-frame requirement, a device-health reading and, for the gripper,
/// the force limit. Errors come back as "<phase>: <reason>" through fail().
class Cell {
 public:
  Cell(TaskContext& ctx, PickPlaceParams p);
  core::Status open();

  // --- frames and scene ---
  /// A frame scanned after the last command, passing the quality gate; the devices are read
  /// (a silent device ends the run) before it is handed out.
  core::Result<core::FramePtr> fresh_frame();
  /// A fresh frame with the tips and (if `with_part`) the part located; a part is searched near
  /// `near_px` (NaN: the part nearest the tips, or the part ROI).
  core::Result<Scene> look(bool with_part, Vector2d near_px = {kNaN, kNaN});
  /// From now on (until the manipulator moves the tips sideways) a frame whose closed jaws the
  /// locator cannot take apart keeps the tips where they were last seen: closing and lifting
  /// do not move their centre in the image.
  void tips_may_hide(bool on) { tips_may_hide_ = on; }
  cv::Mat gripper_mask(const Scene& s, int grow_px) const;

  // --- motion ---
  core::Status stage_v(const Vector2d& v);
  Vector2d stage_voltage() const { return stage_v_; }
  /// The stage driver's installation limits on one axis, volts.
  std::pair<double, double> stage_range_v(int axis) const;
  core::Status manip_steps(int axis, long n);
  /// Moves the tips by `d_px` in the image through the manipulator calibration.
  core::Status manip_px(const Vector2d& d_px);
  core::Status z_um(double dz_um_down);
  core::Status gripper_opening(double opening_um);
  double opening() const { return opening_um_; }
  double max_opening() const;
  /// A force reading, logged to force.csv; over max_force_un the gripper opens a little and an
  /// error says so.
  core::Result<double> force();

  // --- records ---
  void enter(Phase p);
  Phase phase() const { return phase_; }
  core::Error fail(const std::string& reason) const;
  core::Status fail_on(const core::Status& st) const;
  void progress(const std::string& text, const Scene* s, std::map<std::string, double> m = {});
  /// Saves phases/<n>_<phase>.png: the last frame looked at, tips and part marked.
  void end_phase();
  /// Sets the focus (fine WD); the next fresh frame is scanned with it.
  core::Status set_wd_mm(double wd_mm) { return set_sem("wd_mm", wd_mm); }
  /// Sets a SEM parameter; the next fresh frame is scanned with it.
  core::Status set_sem(const std::string& name, double value);
  core::Result<double> get_sem(const std::string& name);
  core::Status write_records(const nlohmann::json& placement);
  double elapsed_sim_s() const;

  TaskContext& ctx() { return ctx_; }
  const PickPlaceParams& params() const { return p_; }
  Calibration cal;
  Plan plan;

 private:
  core::Status health();
  TaskContext& ctx_;
  PickPlaceParams p_;
  QualityGate gate_;
  FreshFrameGate fresh_;
  Phase phase_ = Phase::locate;
  hw::PiezoStage* stage_ = nullptr;
  hw::Manipulator* manip_ = nullptr;
  hw::Gripper* gripper_ = nullptr;
  Vector2d stage_v_{0, 0};
  double opening_um_ = 0;
  double last_force_ = 0;
  std::uint32_t iteration_ = 0;
  core::FramePtr last_frame_;
  Scene last_scene_;
  std::optional<vision::FingerTips> last_tips_;
  bool tips_may_hide_ = false;
  std::int64_t t0_ns_ = -1;
  std::vector<std::array<double, 3>> force_log_;  ///< t_s, phase, force_un
};

// --- phases (pick_place_*.cpp) ---
core::Status locate(Cell& c);
core::Status calibrate(Cell& c);
core::Status align(Cell& c);
core::Status approach(Cell& c);
core::Status grasp(Cell& c);
core::Status carry(Cell& c);
core::Status release(Cell& c);
core::Status verify(Cell& c);

/// The held part to the target by the stage, closed loop on its measured displacement on the
/// substrate (the carry, and the last correction before the release: the stage creeps).
core::Status servo_held(Cell& c, double tol_um, int max_iter);
/// A placed part taken again where it lies, to correct its placement: the open jaws come down
/// `lower_um` (to where they let it go), close on it with force control as in the grasp and
/// lift it 2 um. The held part's image position: `centre_x_px` (where it was let go: the jaws'
/// centre line) and `along_y_px` on the substrate (plus the substrate's displacement now).
core::Status grasp_again(Cell& c, double centre_x_px, double along_y_px, double lower_um);

// --- shared measurements ---
/// Substrate displacement (px, content motion) of `cur` against `ref` in `roi`; nullopt with
/// the reason when phase correlation refuses.
std::optional<Vector2d> substrate_shift(const cv::Mat& ref, const cv::Mat& cur, cv::Rect roi,
                                        std::string* why);
/// The largest rectangle of the frame clear of the gripper and the part (with a margin).
cv::Rect substrate_roi(const Scene& s, double margin_px, const std::vector<cv::Rect>& extra = {});
cv::Mat as_float(const core::Frame& f);
/// The substrate's displacement (px) in `s` since the start frame, chaining the reference frame
/// as it goes (every frame after a stage move must pass through here).
core::Result<Vector2d> substrate_now(Cell& c, const Scene& s);
/// Stage axes of a displacement seen as `px` in the image.
Vector2d px_to_stage_um(const Calibration& cal, const Vector2d& px);
/// Mean grey of the central 60 % of a part at `centre_px` minus the mean of `substrate`.
double grip_contrast(const Vector2d& centre_px, double part_size_um, const Scene& s,
                     const cv::Rect& substrate);
/// From the tips' centre into the gap along the fingers (where a part is held), unit px.
Vector2d inward(const vision::FingerTips& t);
/// An angle difference folded into (-45, 45] (a square part's symmetry).
double fold_square_deg(double a);
/// Part angle relative to the stage's x axis, in the stage frame's sense of rotation.
double stage_angle_deg(const Calibration& cal, double image_angle_deg);

}  // namespace semservo::tasks::handling
