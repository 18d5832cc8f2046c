// When the fit's start trials (short articulated fits from the best orientations, in rounds of two
// coarse iterations) stop, and which trials a round drops.
#ifndef SYMSCAPE_INTERNAL_FIT_TRIALS_H_
#define SYMSCAPE_INTERNAL_FIT_TRIALS_H_

#include <algorithm>
#include <limits>
#include <vector>

namespace symscape::internal {

// Trials run at least this many iterations (while more than one is alive).
inline constexpr int kTrialIterations = 10;
// On a posed full scan the trials go on after kTrialIterations, in the same rounds, up to
// kPosedTrialIterations, while an alive trial's score still fell by more than kTrialSettlingGain
// in its last round. A start whose limbs have far to move (the rest pose on a strongly posed scan)
// can trail a wrong orientation of a library pose at 10 iterations and overtake it later: posed
// #66 of the 3-scan benchmark set, the rest pose in the right orientation scored 0.0426 against
// 0.0385 for library pose #25 turned 168° at 10 iterations (both still falling 6% a round), 0.0348
// against 0.0354 at 16 and 0.0312 against 0.0347 at 20; fitted on from the 10-iteration winner
// the scan ended at 625 mm M_abs.
inline constexpr int kPosedTrialIterations = 20;
inline constexpr double kTrialSettlingGain = 0.03;
// A trial this much worse than the best is dropped. Loose on purpose: after a few iterations a
// library start that matches the scan can still score worse than the rest start (its limbs are
// still moving into place), and is only better by the end of the trial. After kTrialIterations
// the limbs have mostly moved and a trial this far behind does not catch up.
inline constexpr double kTrialPruneRatio = 1.6;
inline constexpr double kLateTrialPruneRatio = 1.25;
// After the first round (two rigid iterations) a trial this far behind the best is dropped. On the
// 16 posed benchmark scans the trial that won was at most 1.31x behind after its first round
// (posed #75: 0.0488 against the rest pose's 0.0371), and dropping the others at 1.4x changed no
// fit of the 40 benchmark scans (posed, shapes, single views); a second round would have cost
// each of them a 20-component β step, about as much as the rest of the round.
inline constexpr double kFirstRoundPruneRatio = 1.4;
// After kTrialIterations at most this many trials go on, the best-scoring. On the two 8-scan posed
// benchmark sets, the trial that won was among the best two at 10 iterations on every scan whose
// trials went past 10 (5 of 16), while 4-7 trials were still alive (4 to 6 more iterations each,
// about 45% of those fits' time).
inline constexpr int kLateTrials = 3;

// One trial's scores after its last round (infinity before it ran) and whether it is alive.
// `outranked`: PruneTrials dropped it only because kLateTrials others scored better, while it
// was still within the ratio of the best; such a trial was not beaten.
struct TrialProgress {
  double score = 0;
  double previous_score = 0;
  bool alive = true;
  bool outranked = false;
};

// Whether the trials take another round after `done` iterations: while more than one is alive,
// up to kTrialIterations, then up to `extra_iterations` more while one of the alive trials is still
// settling (see kTrialSettlingGain; the fit allows them on posed full scans, see
// PosedTrialExtraIterations).
inline bool TrialsGoOn(const std::vector<TrialProgress>& trials, int done, int extra_iterations) {
  int alive = 0;
  bool settling = false;
  for (const TrialProgress& t : trials) {
    alive += t.alive;
    settling = settling || (t.alive && t.score < (1 - kTrialSettlingGain) * t.previous_score);
  }
  if (alive < 2) return false;
  if (done < kTrialIterations) return true;
  return done < kTrialIterations + extra_iterations && settling;
}

// The iterations a posed full scan's trials may take past kTrialIterations: the winner's count
// against the stages' budget of `max_iterations` (its fit then runs as many iterations in all as
// without them), so never more than that budget: whole rounds of two within it.
inline int PosedTrialExtraIterations(int max_iterations) {
  return std::clamp(max_iterations / 2 * 2, 0, kPosedTrialIterations - kTrialIterations);
}

// The prune ratio of the round that ends after `done` iterations.
inline double TrialPruneRatio(int done) {
  if (done <= 2) return kFirstRoundPruneRatio;
  return done <= kTrialIterations ? kTrialPruneRatio : kLateTrialPruneRatio;
}

// Drops the trials that the round ending after `done` iterations leaves behind: those scoring
// worse than TrialPruneRatio(done) times the best alive, and from kTrialIterations on all but the
// kLateTrials best (the earlier of equal scores first; these are marked outranked).
inline void PruneTrials(int done, std::vector<TrialProgress>* trials) {
  double best = std::numeric_limits<double>::infinity();
  for (const TrialProgress& t : *trials) best = t.alive ? std::min(best, t.score) : best;
  for (TrialProgress& t : *trials) t.alive = t.alive && t.score <= TrialPruneRatio(done) * best;
  if (done < kTrialIterations) return;
  std::vector<size_t> alive;
  for (size_t k = 0; k < trials->size(); ++k) {
    if ((*trials)[k].alive) alive.push_back(k);
  }
  std::stable_sort(alive.begin(), alive.end(), [trials](size_t a, size_t b) {
    return (*trials)[a].score < (*trials)[b].score;
  });
  for (size_t k = kLateTrials; k < alive.size(); ++k) {
    (*trials)[alive[k]].alive = false;
    (*trials)[alive[k]].outranked = true;
  }
}

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_FIT_TRIALS_H_
