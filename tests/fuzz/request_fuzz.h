// The request fuzz target: arbitrary bytes through the server's request decoding and validation
// (server/proto_conversions.h) for every rpc, and on through the model work a validated request
// reaches, against a small toy model. The first byte selects the rpc; the rest is the request.
#ifndef SYMSCAPE_TESTS_FUZZ_REQUEST_FUZZ_H_
#define SYMSCAPE_TESTS_FUZZ_REQUEST_FUZZ_H_

#include <cstddef>
#include <cstdint>

namespace symscape::fuzz {

// Input layout: byte 0 % kNumTargets selects one of these, bytes 1.. are its payload.
enum Target : uint8_t {
  kGetModelInfo = 0,  // GetModelInfoRequest
  kFit = 1,           // FitRequest (Fit and FitStream decode the same way)
  kSynthesize = 2,    // SynthesizeRequest
  kAnimate = 3,       // an Animate stream: varint-length-prefixed AnimateRequest messages
  kBenchmark = 4,     // BenchmarkRequest
  kQuantize = 5,      // QuantizeInt16 on raw data: 8-byte double step, then float32 xyz triples
  kNumTargets = 6,
};

// Points a fuzzed scan may have (the server's --max-points for the fuzz runs): small, so a run
// stays fast, but large enough for every decoding path.
inline constexpr int kFuzzMaxPoints = 2000;
// Frames of a fuzzed Animate stream that are skinned; later ones are only parsed.
inline constexpr int kMaxFuzzFrames = 64;

// Runs one input. Returns normally for every input the server handles correctly; a broken
// contract (an error that is not INVALID_ARGUMENT naming its field, a decoded value outside its
// documented range, a non-finite mesh from valid parameters, a wrong int16 encoding) aborts
// with a message on stderr, which libFuzzer and the replay driver report as a failure.
void RunOneInput(const uint8_t* data, size_t size);

}  // namespace symscape::fuzz

#endif  // SYMSCAPE_TESTS_FUZZ_REQUEST_FUZZ_H_
