"""Sample from a left-right HMM2, decode the samples, print the agreement."""

from hmm2torch.demo import main

if __name__ == "__main__":
    main()
